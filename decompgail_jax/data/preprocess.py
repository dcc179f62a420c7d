"""WOMD scenarios -> fixed-shape `Scene` records, and the parallel, resumable preprocessing job.

`scene_from_scenario` fills one `Scene` (numpy). `preprocess` turns every input TFRecord shard into
one ArrayRecord shard `DIR/<input name>.arrayrecord` plus a sidecar `DIR/<input name>.done.json`
(written last: a shard without a matching sidecar is redone), then writes `DIR/manifest.json`.

Scenario indices are global and deterministic: the inputs are sorted, the records of every input
are counted first (a header scan), and record r of input s gets index offset[s] + r.
`manifest["scenario_ids"][i]` is the id of index i ("" for a record that was skipped).
"""
from __future__ import annotations

import dataclasses
import errno
import glob
import json
import multiprocessing
import os
import time

import ml_collections
import numpy as np

from decompgail_jax.data import cache
from decompgail_jax.data import map_tokens as mt
from decompgail_jax.data import neighbours as nbr
from decompgail_jax.data import scenario as scn
from decompgail_jax.data import tfrecord
from decompgail_jax.data.scene import Scene
from decompgail_jax.errors import ScenarioError, UserError

MANIFEST = "manifest.json"
SIDECAR_SUFFIX = ".done.json"
_I32 = np.iinfo(np.int32)
# Neighbour histograms (neighbours.py) count at most this many targets per graph and scene: the
# map-map count is O(targets x M); 16 a scene are millions over a WOMD split, and keep the counting
# well below build_scene's own time.
NEIGHBOUR_TARGETS = 16


# ----------------------------------------------------------------------------------------------
# One scenario -> one Scene.

@dataclasses.dataclass(frozen=True)
class SceneStats:
  """What one scene used: counts before any cap (for the dataset summary and sizing the maxima)."""
  agents: int
  eval_agents: int
  map_pieces: int
  map_kept: int
  edge_points: int
  lane_points: int
  signal_lanes: int
  remapped_other: int
  remapped_unset: int


def _check_i32(values: np.ndarray, where: str, field: str) -> np.ndarray:
  values = np.asarray(values, np.int64)
  if values.size and (values.min() < _I32.min or values.max() > _I32.max):
    raise ScenarioError(f"{where}: field {field} has ids outside int32")
  return values.astype(np.int32)


def _flatten_polylines(polys: scn.Polylines, keep: np.ndarray, cap: int, where: str, field: str):
  """Points of the kept features, contiguous in proto order, padded to `cap`: xyz [cap, 3], poly [cap], id [cap]."""
  feats = np.nonzero(keep)[0]
  pts = [polys.points(f) for f in feats]
  n = int(sum(len(p) for p in pts))
  if n > cap:
    raise ScenarioError(f"{where}: field {field} needs {n} points, more than the configured maximum {cap}")
  xyz = np.zeros((cap, 3), np.float32)
  poly = np.full(cap, -1, np.int32)
  fid = np.full(cap, -1, np.int32)
  if n:
    xyz[:n] = np.concatenate(pts)
    counts = polys.count[feats]
    poly[:n] = np.repeat(np.arange(len(feats), dtype=np.int32), counts)
    fid[:n] = np.repeat(_check_i32(polys.feature_id[feats], where, field), counts)
  return xyz, poly, fid, n


def build_scene(sc: scn.Scenario, data_cfg: ml_collections.ConfigDict, scenario_index: int = 0,
                source: str = "") -> tuple[Scene, SceneStats]:
  """Fills every field of a `Scene` (see scene.py) from a parsed scenario; also returns its stats.

  Raises `ScenarioError` (one line naming the scenario and the field) for more sim agents than
  max_agents, more steps than num_steps, a current index other than the configured one, or an
  overflow of a metric maximum (road-edge points, surface-street lane points, signal lanes).
  """
  where = f"{source + ': ' if source else ''}scenario {sc.scenario_id}"
  T, A, M = int(data_cfg.num_steps), int(data_cfg.max_agents), int(data_cfg.max_map_tokens)
  tr = sc.tracks
  t_log = sc.num_steps
  if t_log > T:
    raise ScenarioError(f"{where}: field tracks.states has {t_log} steps, more than num_steps={T}")
  if sc.current_time_index != int(data_cfg.current_index):
    raise ScenarioError(f"{where}: field current_time_index={sc.current_time_index}, expected {data_cfg.current_index}")
  idx = np.nonzero(sc.sim_agent_mask)[0]
  n = len(idx)
  if n > A:
    raise ScenarioError(f"{where}: field tracks has {n} agents valid at the current step, more than max_agents={A}")

  d = {}
  valid = np.zeros((A, T), bool)
  valid[:n, :t_log] = tr.valid[idx]
  d["agent_mask"] = np.arange(A) < n
  d["agent_valid"] = valid

  def per_step(*names):
    out = np.zeros((A, T, len(names)), np.float32)
    for k, name in enumerate(names):
      out[:n, :t_log, k] = getattr(tr, name)[idx]
    out[~valid] = 0.0  # invalid steps hold zeros (as WOMD stores them), whatever the proto had
    return out

  d["agent_xyz"] = per_step("x", "y", "z")
  d["agent_heading"] = per_step("heading")[..., 0]
  d["agent_vel"] = per_step("vx", "vy")
  box = per_step("length", "width", "height")
  d["agent_box"] = box
  nvalid = valid.sum(1)
  d["agent_shape"] = (box.sum(1) / np.maximum(nvalid, 1)[:, None]).astype(np.float32)
  ptype = np.zeros(A, np.int32)
  ptype[:n] = tr.object_type[idx]
  mtype = np.zeros(A, np.int32)
  known = (ptype >= scn.TYPE_VEHICLE) & (ptype <= scn.TYPE_CYCLIST)
  mtype[known] = ptype[known] - 1  # OTHER / UNSET sim agents become vehicles for the model
  d["agent_type"] = mtype
  d["agent_proto_type"] = ptype
  aid = np.full(A, -1, np.int32)
  aid[:n] = _check_i32(tr.object_id[idx], where, "tracks.id")
  d["agent_id"] = aid
  role = np.zeros((A, 3), bool)
  role[:n] = np.stack([tr.is_sdc[idx], tr.is_object_of_interest[idx], tr.is_track_to_predict[idx]], -1)
  d["agent_role"] = role
  d["agent_eval"] = role[:, 0] | role[:, 2]

  pieces = mt.scenario_pieces(sc, float(data_cfg.map.gap_m), float(data_cfg.map.step_m),
                              float(data_cfg.map.polygon_step_m))
  sdc_xy = np.array([tr.x[sc.sdc_track_index, sc.current_time_index], tr.y[sc.sdc_track_index, sc.current_time_index]])
  keep = mt.select_nearest(pieces, sdc_xy, M)
  k = len(keep)
  d["map_mask"] = np.arange(M) < k
  for name, src, shape, dt in (("map_pos", pieces.pos, (M, 3, 2), np.float32), ("map_theta", pieces.theta, (M,), np.float32),
                               ("map_type", pieces.point_type, (M,), np.int32), ("map_pl_type", pieces.pl_type, (M,), np.int32),
                               ("map_light", pieces.light, (M,), np.int32)):
    a = np.zeros(shape, dt)
    a[:k] = src[keep]
    d[name] = a

  edges = sc.road_edges
  d["edge_xyz"], d["edge_poly"], _, n_edge = _flatten_polylines(
      edges, edges.count >= 2, int(data_cfg.max_edge_points), where, "road_edge")
  lanes = sc.lanes
  d["lane_xyz"], d["lane_poly"], d["lane_id"], n_lane = _flatten_polylines(
      lanes, (lanes.feature_type == scn.LANE_SURFACE_STREET) & (lanes.count >= 2), int(data_cfg.max_lane_points),
      where, "lane (surface street)")

  dms = sc.dynamic_map_states
  L, n_sig, t_dyn = int(data_cfg.max_signal_lanes), int(dms.lane_id.shape[0]), dms.num_steps
  if n_sig > L:
    raise ScenarioError(f"{where}: field dynamic_map_states has {n_sig} signalised lanes, more than max_signal_lanes={L}")
  if t_dyn > T:
    raise ScenarioError(f"{where}: field dynamic_map_states has {t_dyn} steps, more than num_steps={T}")
  sig_id = np.full(L, -1, np.int32)
  sig_id[:n_sig] = _check_i32(dms.lane_id, where, "dynamic_map_states.lane_states.lane")
  state = np.zeros((T, L), np.int32)
  state[:t_dyn, :n_sig] = dms.state
  present = np.zeros((T, L), bool)
  present[:t_dyn, :n_sig] = dms.present
  stop = np.zeros((T, L, 2), np.float32)
  stop[:t_dyn, :n_sig] = dms.stop_point[..., :2]
  d.update(signal_lane_id=sig_id, signal_state=state, signal_present=present, signal_stop=stop)
  d["scenario_index"] = np.asarray(scenario_index, np.int32)
  d["num_steps"] = np.asarray(t_log, np.int32)

  sim_types = tr.object_type[idx]
  stats = SceneStats(agents=n, eval_agents=int(d["agent_eval"].sum()), map_pieces=pieces.num_pieces, map_kept=k,
                     edge_points=n_edge, lane_points=n_lane, signal_lanes=n_sig,
                     remapped_other=int((sim_types == scn.TYPE_OTHER).sum()),
                     remapped_unset=int((sim_types == scn.TYPE_UNSET).sum()))
  return Scene.from_dict(d), stats


def scene_from_scenario(sc: scn.Scenario, data_cfg: ml_collections.ConfigDict, scenario_index: int = 0) -> Scene:
  """The `Scene` (numpy) of one parsed scenario; see `build_scene`."""
  return build_scene(sc, data_cfg, scenario_index)[0]


# ----------------------------------------------------------------------------------------------
# The job.

def count_records(path: str) -> int:
  """Record slots of a TFRecord file as `read_tfrecord_resilient` yields them (header scan, no payload read).

  A damaged header (truncated, bad length CRC) counts as one slot; the scan goes on at the next intact record.
  """
  return sum(1 for _ in tfrecord.record_slots(path))


def resolve_inputs(input_glob: str) -> list[str]:
  """Sorted input files: a folder's files, or a glob's matches (absolute paths)."""
  if os.path.isdir(input_glob):
    paths = [os.path.join(input_glob, f) for f in os.listdir(input_glob) if not f.startswith(".")]
  else:
    paths = glob.glob(os.path.expanduser(input_glob))
  paths = sorted(os.path.abspath(p) for p in paths if os.path.isfile(p))
  if not paths:
    raise FileNotFoundError(f"{input_glob}: no input files match")
  names = [os.path.basename(p) for p in paths]
  if len(set(names)) != len(names):
    dup = next(n for n in names if names.count(n) > 1)
    raise UserError(f"{input_glob}: two input files are named {dup}; their cache shards would collide")
  return paths


def _fingerprint(cfg_dict: dict, split: str) -> str:
  return json.dumps({"config": cfg_dict, "split": split}, sort_keys=True)


def _disk_full(path: str) -> UserError:
  return UserError(f"{path}: no space left on device (finished shards are kept; free space and rerun to resume)")


def _is_disk_full(e: OSError) -> bool:
  return e.errno in (errno.ENOSPC, errno.EDQUOT)


def _write_json(path: str, obj) -> None:
  """Atomically (temp name + rename; the temp file goes on failure); a full disk is a one-line UserError."""
  tmp = f"{path}.tmp-{os.getpid()}"
  try:
    with open(tmp, "w") as f:
      json.dump(obj, f, indent=1, sort_keys=True)
      f.write("\n")
    os.replace(tmp, path)
  except OSError as e:
    if _is_disk_full(e):
      raise _disk_full(path) from None
    raise
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def _empty_stats() -> dict:
  return {k: 0 for k in ("agents_sum", "agents_max", "eval_agents_sum", "map_pieces_sum", "map_pieces_max",
                         "map_overflow_scenes", "edge_points_max", "lane_points_max", "signal_lanes_max",
                         "remapped_other", "remapped_unset")}


def _add_stats(acc: dict, s: SceneStats) -> None:
  acc["agents_sum"] += s.agents
  acc["agents_max"] = max(acc["agents_max"], s.agents)
  acc["eval_agents_sum"] += s.eval_agents
  acc["map_pieces_sum"] += s.map_pieces
  acc["map_pieces_max"] = max(acc["map_pieces_max"], s.map_pieces)
  acc["map_overflow_scenes"] += int(s.map_kept < s.map_pieces)
  for k in ("edge_points", "lane_points", "signal_lanes"):
    acc[k + "_max"] = max(acc[k + "_max"], getattr(s, k))
  acc["remapped_other"] += s.remapped_other
  acc["remapped_unset"] += s.remapped_unset


def _merge_stats(acc: dict, other: dict) -> None:
  for k, v in other.items():
    acc[k] = max(acc[k], v) if k.endswith("_max") else acc[k] + v


def _process_shard(task: dict) -> dict:
  """Worker: one input TFRecord -> one ArrayRecord shard + its sidecar. Returns the sidecar dict."""
  cfg = ml_collections.ConfigDict(task["config"])
  path, out, records, offset = task["input"], task["output_path"], task["records"], task["offset"]
  ids = [""] * records
  errors, stats = [], _empty_stats()
  graphs = task["graphs"]
  hists: dict[str, list[int]] = {}
  skipped = unread = 0

  def on_error(i, e):
    nonlocal skipped, unread
    skipped += 1
    unread += getattr(e, "unread", 0)  # bytes of damaged records (tfrecord.SkippedRecordError)
    errors.append(" ".join(str(e).split()))

  def scenes():
    for i, sc in scn.read_scenarios(path, on_error=on_error):
      if i >= records:
        raise UserError(f"{path}: has more records than counted ({records}); did it change during preprocessing?")
      try:
        scene, s = build_scene(sc, cfg, offset + i, source=f"{path} record {i}")
      except ScenarioError as e:
        on_error(i, e)
        continue
      ids[i] = sc.scenario_id
      _add_stats(stats, s)
      if graphs:
        hists.update(nbr.add_histograms(hists, nbr.scene_histograms(scene, graphs, NEIGHBOUR_TARGETS)))
      yield cache.encode_scene(scene)

  try:
    n = cache.write_shard(out, scenes(), task["writer_options"])
  except OSError as e:
    if _is_disk_full(e):  # every later shard would fail too: stop the job, keep the finished shards
      raise _disk_full(out) from None
    return {"input": path, "output": task["output"], "done": False, "error": " ".join(str(e).split())}
  except UserError as e:
    return {"input": path, "output": task["output"], "done": False, "error": " ".join(str(e).split())}
  side = {"input": path, "input_size": task["input_size"], "input_mtime_ns": task["input_mtime_ns"],
          "output": task["output"], "offset": offset, "records": records, "scenarios": n, "skipped": skipped,
          "unread_bytes": unread, "errors": errors, "scenario_ids": ids, "stats": stats, "neighbours": hists,
          "bytes": os.path.getsize(out), "fingerprint": task["fingerprint"], "done": True}
  _write_json(task["sidecar"], side)
  return side


def _process_indexed(item: tuple[int, dict]) -> tuple[int, dict]:
  return item[0], _process_shard(item[1])


def _is_done(task: dict) -> dict | None:
  """The sidecar of a finished shard that matches this task, else None."""
  try:
    with open(task["sidecar"]) as f:
      side = json.load(f)
  except (OSError, ValueError):
    return None
  same = all(side.get(k) == task[k] for k in ("input", "input_size", "input_mtime_ns", "offset", "records",
                                              "fingerprint", "output"))
  try:
    ok_file = os.path.getsize(task["output_path"]) == side.get("bytes")
  except OSError:
    ok_file = False
  return side if same and ok_file and side.get("done") else None


def _remove_stale_temps(output_dir: str) -> int:
  n = 0
  for p in glob.glob(os.path.join(output_dir, ".*.tmp-*")) + glob.glob(os.path.join(output_dir, "*.tmp-*")):
    os.remove(p)
    n += 1
  return n


def preprocess(input_glob: str, output_dir: str, data_cfg: ml_collections.ConfigDict, workers: int = 1,
               split: str = "training", progress: bool = True, graphs: dict | None = None) -> dict:
  """Preprocesses every TFRecord matching `input_glob` into `output_dir`; returns the manifest.

  One ArrayRecord shard per input shard; `workers` > 1 runs shards in a process pool. Finished
  shards (sidecar matching input size/mtime, offset and config) are skipped; stale temp files of an
  interrupted run are removed and their shards redone. Corrupt records and unusable scenarios (NaN / inf
  values included) are logged in the manifest's "errors" and counted in "skipped", the bytes of corrupt
  records that were not read in "unread_bytes" (per shard and in all); a shard that cannot be read at all is
  reported (not done) and retried by the next run. With `graphs` (`neighbours.preset_graphs` of the
  model presets) "neighbours" holds, per graph and radius, the histogram of sources within the radius over sampled targets (neighbours.py,
  NEIGHBOUR_TARGETS per scene), so the summary says how often each preset's caps bind.
  The manifest also has "reused" / "elapsed_s"
  keys in the returned dict only (the file on disk is deterministic).
  """
  from tqdm import tqdm

  t0 = time.time()
  inputs = resolve_inputs(input_glob)
  if os.path.exists(output_dir) and not os.path.isdir(output_dir):
    raise UserError(f"{output_dir}: the output exists and is not a folder (give a cache folder)")
  os.makedirs(output_dir, exist_ok=True)
  _remove_stale_temps(output_dir)
  cfg_dict = data_cfg.to_dict()
  fp = _fingerprint(cfg_dict, split)
  tasks, offset = [], 0
  for p in inputs:
    st = os.stat(p)
    records = count_records(p)
    name = os.path.basename(p) + cache.SHARD_SUFFIX
    tasks.append({"input": p, "input_size": st.st_size, "input_mtime_ns": st.st_mtime_ns, "records": records,
                  "offset": offset, "output": name, "output_path": os.path.join(output_dir, name),
                  "sidecar": os.path.join(output_dir, name + SIDECAR_SUFFIX), "config": cfg_dict,
                  "fingerprint": fp, "graphs": graphs or {}, "writer_options": str(data_cfg.get("array_record_options", cache.DEFAULT_WRITER_OPTIONS))})
    offset += records
  if offset > _I32.max:
    raise UserError(f"{input_glob}: {offset} records exceed the int32 scenario_index range")

  results = {}
  for i, t in enumerate(tasks):
    side = _is_done(t)
    if side is not None:
      results[i] = side
  todo = [i for i in range(len(tasks)) if i not in results]
  bar = tqdm(total=len(tasks), initial=len(results), desc=f"preprocess {split}", unit="shard", disable=not progress)
  n_ok = sum(r["scenarios"] for r in results.values())
  try:
    if workers > 1 and len(todo) > 1:
      # forkserver: workers fork from a clean server that imported this module once (no fork of
      # a caller that may hold JAX threads, no re-import per worker as with spawn).
      ctx = multiprocessing.get_context("forkserver")
      ctx.set_forkserver_preload([__name__])
      with ctx.Pool(min(workers, len(todo))) as pool:
        for i, res in pool.imap_unordered(_process_indexed, [(i, tasks[i]) for i in todo]):
          results[i] = res
          n_ok += res.get("scenarios", 0)
          bar.set_postfix(scenarios=n_ok)
          bar.update(1)
    else:
      for i in todo:
        results[i] = _process_shard(tasks[i])
        n_ok += results[i].get("scenarios", 0)
        bar.set_postfix(scenarios=n_ok)
        bar.update(1)
  finally:
    bar.close()

  ids, errors, shards, stats, hists = [], [], [], _empty_stats(), {}
  for i, t in enumerate(tasks):
    r = results[i]
    if r.get("done"):
      ids += r["scenario_ids"]
      errors += r["errors"]
      _merge_stats(stats, r["stats"])
      hists = nbr.add_histograms(hists, r.get("neighbours", {}))  # sidecars of older runs have none
    else:
      ids += [""] * t["records"]
      errors.append(r["error"])
    shards.append({"input": t["input"], "output": t["output"], "offset": t["offset"], "records": t["records"],
                   "scenarios": r.get("scenarios", 0), "skipped": r.get("skipped", 0), "bytes": r.get("bytes", 0),
                   "unread_bytes": r.get("unread_bytes", 0), "done": bool(r.get("done"))})
  manifest = {"scenarios": sum(s["scenarios"] for s in shards), "skipped": sum(s["skipped"] for s in shards),
              "unread_bytes": sum(s["unread_bytes"] for s in shards),
              "failed_shards": sum(not s["done"] for s in shards), "errors": errors, "shards": shards,
              "config": cfg_dict, "split": split, "input": input_glob, "stats": stats,
              "neighbours": {"targets_per_scene": NEIGHBOUR_TARGETS, "histograms": hists,
                             "presets": {k: {g: list(v) for g, v in spec.items()} for k, spec in (graphs or {}).items()}},
              "scenario_ids": ids}
  _write_json(os.path.join(output_dir, MANIFEST), manifest)
  return dict(manifest, reused=len(tasks) - len(todo), elapsed_s=time.time() - t0)


def load_manifest(cache_dir: str) -> dict:
  path = os.path.join(cache_dir, MANIFEST)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no manifest (is {cache_dir} a preprocessed cache?)")
  with open(path) as f:
    return json.load(f)


def format_summary(manifest: dict, output_dir: str = "") -> str:
  """A short human-readable dataset summary of a manifest (what bin/preprocess prints)."""
  s, n = manifest["stats"], max(manifest["scenarios"], 1)
  cfg = manifest["config"]
  shards = manifest["shards"]
  lines = [
      f"dataset {output_dir or ''} split={manifest['split']}: {manifest['scenarios']} scenarios, "
      f"{manifest['skipped']} skipped, {len(shards)} shards ({manifest.get('reused', 0)} reused, "
      f"{manifest['failed_shards']} failed), {sum(x['bytes'] for x in shards) / 2**20:.1f} MiB",
      f"  agents/scene: mean {s['agents_sum'] / n:.1f}, max {s['agents_max']} (cap {cfg['max_agents']}); "
      f"evaluated mean {s['eval_agents_sum'] / n:.1f}; OTHER->vehicle {s['remapped_other']}, "
      f"UNSET->vehicle {s['remapped_unset']}",
      f"  map pieces/scene: mean {s['map_pieces_sum'] / n:.1f}, max {s['map_pieces_max']} (cap {cfg['max_map_tokens']}, "
      f"{s['map_overflow_scenes']} scenes kept the nearest to the SDC)",
      f"  metric maps: road-edge points max {s['edge_points_max']} (cap {cfg['max_edge_points']}), lane points max "
      f"{s['lane_points_max']} (cap {cfg['max_lane_points']}), signal lanes max {s['signal_lanes_max']} "
      f"(cap {cfg['max_signal_lanes']})",
  ]
  if manifest.get("unread_bytes"):
    lines.append(f"  damaged input: {manifest['unread_bytes']} bytes of corrupt records were not read "
                 f"(see the skipped lines)")
  nb = manifest.get("neighbours")
  if nb and nb["histograms"]:
    table = nbr.preset_table(nb["histograms"], {k: {g: tuple(v) for g, v in spec.items()}
                                                for k, spec in nb["presets"].items()})
    title = f"neighbours within radius per target (<= {nb['targets_per_scene']} sampled targets per graph and scene)"
    lines += ["  " + line for line in nbr.format_table(table, title).splitlines()]
  if "elapsed_s" in manifest:
    lines.append(f"  time: {manifest['elapsed_s']:.1f} s")
  for e in manifest["errors"][:5]:
    lines.append(f"  skipped: {e}")
  if len(manifest["errors"]) > 5:
    lines.append(f"  ... {len(manifest['errors']) - 5} more errors in {MANIFEST}")
  return "\n".join(lines)
