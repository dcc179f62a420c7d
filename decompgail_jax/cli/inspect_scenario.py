"""bin/inspect_scenario: a summary of one scenario of a WOMD TFRecord file.

  bin/inspect_scenario FILE [--index N] [--json]

The text form shows the scenario id, tracks per type, tracks valid at the current step, tracks to
predict, steps, map features per kind with their points, dynamic-map steps and signalised lanes.
`--json` prints exactly one JSON object (keys: scenario_id, num_tracks, tracks_per_type,
num_valid_at_current, num_tracks_to_predict, sdc_track_index, num_steps, current_time_index,
map_features_per_kind, num_map_points).
"""
from __future__ import annotations

import json
import os

from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.data import scenario as scn
from decompgail_jax.data import tfrecord
from decompgail_jax.errors import UserError

TYPE_KEYS = (("vehicle", scn.TYPE_VEHICLE), ("pedestrian", scn.TYPE_PEDESTRIAN), ("cyclist", scn.TYPE_CYCLIST),
             ("other", scn.TYPE_OTHER), ("unset", scn.TYPE_UNSET))


def read_record(path: str, index: int) -> bytes:
  """The payload of record `index` (CRC-checked up to it); one-line errors past the end."""
  if index < 0:
    raise UserError(f"{path}: --index {index} is negative")
  n = 0
  for i, data in enumerate(tfrecord.read_tfrecord(path)):
    if i == index:
      return data
    n = i + 1
  raise UserError(f"{path}: --index {index} is past the end (the file has {n} records)")


def summarize(sc: scn.Scenario) -> dict:
  """The JSON summary of a parsed scenario."""
  types = sc.tracks.object_type
  return {
      "scenario_id": sc.scenario_id,
      "num_tracks": sc.tracks.num_tracks,
      "tracks_per_type": {name: int((types == code).sum()) for name, code in TYPE_KEYS},
      "num_valid_at_current": int(sc.sim_agent_mask.sum()),
      "num_tracks_to_predict": int(sc.tracks.is_track_to_predict.sum()),
      "sdc_track_index": sc.sdc_track_index,
      "num_steps": sc.num_steps,
      "current_time_index": sc.current_time_index,
      "map_features_per_kind": sc.map_feature_counts(),
      "num_map_points": sc.num_map_points(),
  }


def format_text(sc: scn.Scenario, path: str, index: int) -> str:
  s = summarize(sc)
  points = {"lane": sc.lanes.num_points, "road_line": sc.road_lines.num_points, "road_edge": sc.road_edges.num_points,
            "stop_sign": int(sc.stop_signs.feature_id.shape[0]), "crosswalk": sc.crosswalks.num_points,
            "speed_bump": sc.speed_bumps.num_points, "driveway": sc.driveways.num_points}
  dms = sc.dynamic_map_states
  per_type = ", ".join(f"{k} {v}" for k, v in s["tracks_per_type"].items())
  lines = [
      f"{path} record {index}: scenario {s['scenario_id']}",
      f"  steps: {s['num_steps']} (current index {s['current_time_index']})",
      f"  tracks: {s['num_tracks']} ({per_type})",
      f"  valid at the current step: {s['num_valid_at_current']}; tracks to predict: {s['num_tracks_to_predict']}; "
      f"objects of interest: {int(sc.tracks.is_object_of_interest.sum())}; SDC track index: {s['sdc_track_index']}",
      "  map features (features / points):",
  ]
  for k, n in s["map_features_per_kind"].items():
    lines.append(f"    {k:<11s} {n:5d} / {points[k]}")
  lines.append(f"    total points {s['num_map_points']}")
  lines.append(f"  dynamic map: {dms.num_steps} steps, {int(dms.lane_id.shape[0])} signalised lanes "
               f"(max {int(dms.present.sum(1).max()) if dms.num_steps else 0} at one step)")
  return "\n".join(lines)


def main(argv) -> int:
  p = make_parser("inspect_scenario", __doc__.splitlines()[0])
  p.add_argument("file", help="a WOMD scenario TFRecord file")
  p.add_argument("--index", type=int, default=0, help="which record (default 0)")
  p.add_argument("--json", action="store_true", help="print one JSON object")
  args = p.parse_args(argv)
  if os.path.isdir(args.file):  # one file only, so no 'DIR/*' hint
    raise UserError(f"{args.file}: is a folder, not a scenario file; give one file in it, e.g. "
                    f"{os.path.join(args.file, 'NAME.tfrecord')}")
  if not os.path.isfile(args.file):
    raise FileNotFoundError(f"{args.file}: no such file")
  data = read_record(args.file, args.index)
  sc = scn.parse_scenario(data, source=f"{args.file} record {args.index}")
  if args.json:
    print(json.dumps(summarize(sc)))
  else:
    print(format_text(sc, args.file, args.index))
  return 0


if __name__ == "__main__":
  run(main)
