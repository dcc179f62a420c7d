"""Official WOSAC evaluator worker: runs INSIDE .venv-wosac (TensorFlow + waymo-open-dataset 1.6.7).

  .venv-wosac/bin/python decompgail_jax/official/worker.py --scenarios FILE [FILE ...] --rollouts R.npz \
      --config 2025|2024 --out OUT.json [--timings T.json] [--threads N] [--strict]

Inputs: TFRecord files of `Scenario` protos (or files that each hold one serialized Scenario) and a
rollouts `.npz` in the project's layout (x, y, z, heading float32 [S, R, A, 80], object_id int64 [S, A]
padded with -1, scenario_id str [S]). Every scenario of the npz must be in the scenario files;
scenarios of the files that are not in the npz are skipped.
Output: JSON {scenario_id: {SimAgentMetrics field: value}} (written atomically); with --timings also
{scenario_id: {"wall_s": ..., "cpu_s": ...}} for the official metric call alone. One line
`@done SCENARIO_ID WALL_S` per scenario goes to stdout (progress for the caller).

Two workarounds for the modern TF/numpy stack (wosac.md section 12):
 1. the metrics config is parsed from the package's textproto by absolute path
    (`metrics.load_metrics_config` opens a path relative to the working directory);
 2. `converters.scenario_to_joint_scene` is replaced by a copy that hands protobuf plain Python
    lists (numpy 2's `np.bool` has no `__index__`, which the original trips over via EagerTensor).
This script must not import JAX nor decompgail_jax (it is not installed in .venv-wosac); its CRC check
is therefore its own. TensorFlow and the waymo package are imported inside the functions that use them,
so `--help` and argument errors answer before TensorFlow's multi-second import.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time

import numpy as np

CONFIG_FILES = {
    "2025": "challenge_2025_sim_agents_config.textproto",
    "2024": "challenge_2024_config.textproto",
}
ERROR_PREFIX = "official worker: error: "


class WorkerError(Exception):
  """A one-line input error (bad file, missing scenario, invalid rollouts)."""


def _crc32c_table():
  poly, table = 0x82F63B78, []
  for i in range(256):
    c = i
    for _ in range(8):
      c = (c >> 1) ^ poly if c & 1 else c >> 1
    table.append(c)
  return table


_TABLE = _crc32c_table()


def _masked_crc32c(data: bytes) -> int:
  crc = 0xFFFFFFFF
  for b in data:
    crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
  crc ^= 0xFFFFFFFF
  return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _is_tfrecord(path: str) -> bool:
  with open(path, "rb") as f:
    head = f.read(12)
  if len(head) < 12:
    return False
  return _masked_crc32c(head[:8]) == struct.unpack("<I", head[8:])[0]


def iter_scenario_bytes(paths):
  """Yields (source, serialized Scenario) from TFRecord files or single-scenario bytes files."""
  import tensorflow as tf

  for path in paths:
    if not os.path.isfile(path):
      raise WorkerError(f"{path}: no such scenario file")
    if _is_tfrecord(path):
      try:
        for i, rec in enumerate(tf.data.TFRecordDataset(path).as_numpy_iterator()):
          yield f"{path} record {i}", rec
      except tf.errors.DataLossError as e:
        raise WorkerError(f"{path}: corrupt TFRecord ({e.message.splitlines()[0]})") from None
    else:
      with open(path, "rb") as f:
        yield path, f.read()


def load_config(name: str):
  """Workaround 1: the SimAgentMetricsConfig parsed from the textproto the waymo package ships."""
  import waymo_open_dataset
  from google.protobuf import text_format
  from waymo_open_dataset.protos import sim_agents_metrics_pb2

  if name not in CONFIG_FILES:
    raise WorkerError(f"--config: unknown config {name!r} (want one of {sorted(CONFIG_FILES)})")
  for root in waymo_open_dataset.__path__:
    path = os.path.join(root, "wdl_limited", "sim_agents_metrics", CONFIG_FILES[name])
    if os.path.isfile(path):
      cfg = sim_agents_metrics_pb2.SimAgentMetricsConfig()
      with open(path) as f:
        text_format.Parse(f.read(), cfg)
      return cfg
  raise WorkerError(f"{CONFIG_FILES[name]}: not found in the waymo_open_dataset package")


def patch_converters():
  """Workaround 2: `scenario_to_joint_scene` giving protobuf Python lists instead of EagerTensor rows."""
  import tensorflow as tf
  from waymo_open_dataset.protos import sim_agents_submission_pb2
  from waymo_open_dataset.utils import trajectory_utils
  from waymo_open_dataset.utils.sim_agents import converters, submission_specs

  def scenario_to_joint_scene(scenario, challenge_type=submission_specs.ChallengeType.SIM_AGENTS):
    trajectories = trajectory_utils.ObjectTrajectories.from_scenario(scenario)
    sim_agent_ids = submission_specs.get_sim_agent_ids(scenario, challenge_type)
    trajectories = trajectories.gather_objects_by_id(tf.convert_to_tensor(sim_agent_ids))
    config = submission_specs.get_submission_config(challenge_type)
    if challenge_type == submission_specs.ChallengeType.SIM_AGENTS:
      trajectories = trajectories.slice_time(config.current_time_index + 1)
    if trajectories.valid.shape[-1] != config.n_simulation_steps:
      raise ValueError("The Scenario used does not include the right number of time steps. "
                       f"Expected: {config.n_simulation_steps}, Actual: {trajectories.valid.shape[-1]}.")
    if not converters._all_tensor_length_equal(trajectories):  # pylint: disable=protected-access
      raise ValueError("The trajectories used do not have all the contained tensors with the same length.")
    rows = {k: getattr(trajectories, k).numpy().tolist() for k in
            ("x", "y", "z", "heading", "length", "width", "height", "valid", "object_id", "object_type")}
    trajs = [
        sim_agents_submission_pb2.SimulatedTrajectory(
            center_x=rows["x"][i], center_y=rows["y"][i], center_z=rows["z"][i], heading=rows["heading"][i],
            object_id=rows["object_id"][i], length=rows["length"][i], width=rows["width"][i],
            height=rows["height"][i], object_type=rows["object_type"][i], valid=rows["valid"][i])
        for i in range(len(rows["object_id"]))
    ]
    return sim_agents_submission_pb2.JointScene(simulated_trajectories=trajs)

  converters.scenario_to_joint_scene = scenario_to_joint_scene


def build_scenario_rollouts(scenario_id: str, x, y, z, heading, object_id):
  """ScenarioRollouts from one scenario's arrays: x..heading [R, A, 80], object_id [A] (-1 = padding)."""
  from waymo_open_dataset.protos import sim_agents_submission_pb2 as sub

  keep = np.asarray(object_id) >= 0
  ids = [int(i) for i in np.asarray(object_id)[keep]]
  arrs = [np.asarray(a, np.float32)[:, keep] for a in (x, y, z, heading)]
  scenes = []
  for r in range(arrs[0].shape[0]):
    cx, cy, cz, ch = (a[r].tolist() for a in arrs)
    scenes.append(sub.JointScene(simulated_trajectories=[
        sub.SimulatedTrajectory(center_x=cx[a], center_y=cy[a], center_z=cz[a], heading=ch[a], object_id=ids[a])
        for a in range(len(ids))]))
  return sub.ScenarioRollouts(scenario_id=scenario_id, joint_scenes=scenes)


def metrics_to_dict(m) -> dict[str, float]:
  return {f.name: float(getattr(m, f.name)) for f in m.DESCRIPTOR.fields if f.name != "scenario_id"}


def _write_json(path: str, obj) -> None:
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def evaluate(args) -> tuple[dict, dict]:
  import tensorflow as tf

  if args.threads:
    tf.config.threading.set_intra_op_parallelism_threads(args.threads)
    tf.config.threading.set_inter_op_parallelism_threads(args.threads)
  from waymo_open_dataset.protos import scenario_pb2
  from waymo_open_dataset.utils.sim_agents import submission_specs
  from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics

  patch_converters()
  config = load_config(args.config)
  if not os.path.isfile(args.rollouts):
    raise WorkerError(f"{args.rollouts}: no such rollouts file")
  with np.load(args.rollouts, allow_pickle=False) as z:
    missing = [k for k in ("x", "y", "z", "heading", "object_id", "scenario_id") if k not in z.files]
    if missing:
      raise WorkerError(f"{args.rollouts}: missing array(s) {', '.join(missing)}")
    ro = {k: z[k] for k in ("x", "y", "z", "heading", "object_id", "scenario_id")}
  row = {str(s): i for i, s in enumerate(ro["scenario_id"])}
  results, timings = {}, {}
  for source, data in iter_scenario_bytes(args.scenarios):
    sc = scenario_pb2.Scenario()
    try:
      sc.ParseFromString(data)
    except Exception as e:  # protobuf DecodeError
      raise WorkerError(f"{source}: not a Scenario proto ({e})") from None
    i = row.get(sc.scenario_id)
    if i is None or sc.scenario_id in results:
      continue
    sr = build_scenario_rollouts(sc.scenario_id, ro["x"][i], ro["y"][i], ro["z"][i], ro["heading"][i],
                                 ro["object_id"][i])
    if args.strict:
      try:
        submission_specs.validate_scenario_rollouts(sr, sc)
      except ValueError as e:
        raise WorkerError(f"scenario {sc.scenario_id}: invalid rollouts ({' '.join(str(e).split())})") from None
    t0, c0 = time.perf_counter(), time.process_time()
    m = metrics.compute_scenario_metrics_for_bundle(config, sc, sr)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    results[sc.scenario_id] = metrics_to_dict(m)
    timings[sc.scenario_id] = {"wall_s": wall, "cpu_s": cpu}
    print(f"@done {sc.scenario_id} {wall:.3f}", flush=True)
  lost = [s for s in row if s not in results]
  if lost:
    raise WorkerError(f"scenario {lost[0]} of {args.rollouts} not found in the scenario files"
                      + (f" (and {len(lost) - 1} more)" if len(lost) > 1 else ""))
  return results, timings


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="official-worker", description=__doc__.splitlines()[0])
  p.add_argument("--scenarios", nargs="+", required=True)
  p.add_argument("--rollouts", required=True)
  p.add_argument("--config", default="2025", choices=sorted(CONFIG_FILES))
  p.add_argument("--out", required=True)
  p.add_argument("--timings")
  p.add_argument("--threads", type=int, default=0, help="TF intra/inter-op threads (0: TF default)")
  p.add_argument("--strict", action="store_true", help="run the official submission_specs validation first")
  args = p.parse_args(argv)
  try:
    results, timings = evaluate(args)
  except WorkerError as e:
    print(ERROR_PREFIX + " ".join(str(e).split()), file=sys.stderr, flush=True)
    return 2
  _write_json(args.out, results)
  if args.timings:
    _write_json(args.timings, timings)
  return 0


if __name__ == "__main__":
  sys.exit(main())
