"""WOSAC sim-agents submissions: validation, `SimAgentsChallengeSubmission` shards, the `.tar.gz`, and reading back.

Rollouts use the project's layout (the `.npz` format), a dict of numpy arrays:
  x, y, z, heading: float32 [S, R, A, 80]; object_id: int64 [S, A] (padded with -1); scenario_id: str [S].
Submission format (wosac.md section 13): one `SimAgentsChallengeSubmission` per shard, each repeating the
metadata and holding a subset of the `ScenarioRollouts`; shards named `submission.binproto-NNNNN-of-NNNNN`;
the leaderboard takes a `.tar.gz` of the shards at the archive root (bare member names).
Only numpy and the WOMD protos are used here.
"""
from __future__ import annotations

import glob
import io
import math
import os
import re
import tarfile
import tempfile
import zipfile
import zlib
from typing import Iterable, Mapping

import numpy as np
from tqdm import tqdm

from decompgail_jax.errors import UserError

N_ROLLOUTS, N_STEPS = 32, 80
ROLLOUT_KEYS = ("x", "y", "z", "heading")
SHARD_RE = re.compile(r".*\.binproto(-\d{5}-of-\d{5})?$")
SHARD_BASENAME = "submission.binproto"
_MAX_SHARD_BYTES = 2**31 - 1  # the protobuf message limit
METADATA_FIELDS = ("account_name", "unique_method_name", "authors", "affiliation", "description", "method_link",
                   "uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining", "public_model_names",
                   "num_model_parameters", "acknowledge_complies_with_closed_loop_requirement")
_BOOL_FIELDS = ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining",
                "acknowledge_complies_with_closed_loop_requirement")
_LIST_FIELDS = ("authors", "public_model_names")
_REQUIRED_TEXT = ("account_name", "unique_method_name", "affiliation", "num_model_parameters")


def _check_layout(rollouts: Mapping[str, np.ndarray], where: str = "rollouts") -> None:
  missing = [k for k in (*ROLLOUT_KEYS, "object_id", "scenario_id") if k not in rollouts]
  if missing:
    raise UserError(f"{where}: missing array(s) {', '.join(missing)}")
  shape = np.shape(rollouts["x"])
  if len(shape) != 4:
    raise UserError(f"{where}: field x has shape {shape}, want [S, R, A, T]")
  for k in ROLLOUT_KEYS:
    if np.shape(rollouts[k]) != shape:
      raise UserError(f"{where}: field {k} has shape {np.shape(rollouts[k])}, x has {shape}")
  if np.shape(rollouts["object_id"]) != (shape[0], shape[2]):
    raise UserError(f"{where}: field object_id has shape {np.shape(rollouts['object_id'])}, want {(shape[0], shape[2])}")
  if np.shape(rollouts["scenario_id"]) != (shape[0],):
    raise UserError(f"{where}: field scenario_id has shape {np.shape(rollouts['scenario_id'])}, want {(shape[0],)}")


def validate_rollouts(rollouts: Mapping[str, np.ndarray], sim_agent_ids: Mapping[str, np.ndarray],
                      n_rollouts: int | None = N_ROLLOUTS, n_steps: int = N_STEPS, require_all: bool = True,
                      where: str = "rollouts") -> None:
  """Checks every scenario before anything is written; raises a one-line `UserError` on the first problem.

  Args:
    rollouts: the rollout layout (x, y, z, heading [S, R, A, T], object_id [S, A], scenario_id [S]).
    sim_agent_ids: scenario_id -> int array of the sim-agent object ids (tracks valid at the current step).
    n_rollouts: required R (None: any R).
    n_steps: required T.
    require_all: every scenario of `sim_agent_ids` must be in `rollouts` (a full submission).
  Checks: R and T, unique scenario ids, every rollout scenario known, per scenario exactly the sim-agent ids
  (none missing, none extra, no duplicates) and finite x, y, z, heading for every real agent.
  """
  _check_layout(rollouts, where)
  S, R, A, T = np.shape(rollouts["x"])
  if n_rollouts is not None and R != n_rollouts:
    raise UserError(f"{where}: {R} rollouts per scenario, WOSAC wants exactly {n_rollouts}")
  if T != n_steps:
    raise UserError(f"{where}: {T} steps per rollout, WOSAC wants exactly {n_steps}")
  sids = [str(s) for s in np.asarray(rollouts["scenario_id"])]
  seen = set()
  for s in sids:
    if s in seen:
      raise UserError(f"{where}: scenario {s} appears more than once")
    seen.add(s)
  if require_all:
    lost = [s for s in sim_agent_ids if s not in seen]
    if lost:
      more = f" (and {len(lost) - 1} more)" if len(lost) > 1 else ""
      raise UserError(f"{where}: scenario {lost[0]} has no rollouts{more}")
  oids = np.asarray(rollouts["object_id"])
  for i, s in enumerate(sids):
    if s not in sim_agent_ids:
      raise UserError(f"{where}: scenario {s} is not among the scenarios")
    real = oids[i] >= 0
    ids = oids[i][real]
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
      raise UserError(f"{where}: scenario {s}: agent {int(uniq[counts > 1][0])} appears more than once")
    want = np.asarray(sim_agent_ids[s], np.int64)
    missing = np.setdiff1d(want, ids)
    if missing.size:
      raise UserError(f"{where}: scenario {s}: sim agent {int(missing[0])} is missing"
                      + (f" (and {missing.size - 1} more)" if missing.size > 1 else ""))
    extra = np.setdiff1d(ids, want)
    if extra.size:
      raise UserError(f"{where}: scenario {s}: agent {int(extra[0])} is not a sim agent (not valid at the current step)")
    for k in ROLLOUT_KEYS:
      v = np.asarray(rollouts[k][i])[:, real]
      bad = ~np.isfinite(v)
      if bad.any():
        r, a, t = (int(j[0]) for j in np.nonzero(bad))
        raise UserError(f"{where}: scenario {s}: agent {int(ids[a])}: non-finite {k} at rollout {r} step {t}")


def sim_agent_ids_of(scenario) -> np.ndarray:
  """int64 [N]: the sim-agent ids of a parsed `Scenario` (tracks valid at current_time_index), track order."""
  return scenario.tracks.object_id[scenario.sim_agent_mask].astype(np.int64)


def format_num_params(n: int) -> str:
  """The parameter count as WOSAC wants it: an integer plus a K / M / B suffix, rounded half up.

  1161344 -> "1M", 7001024 -> "7M", 200000 -> "200K", 999 -> "999", 1500 -> "2K", 999999 -> "1M" (a
  rounded 1000K moves on to the next suffix).
  """
  n = int(n)
  if n < 0:
    raise UserError(f"num_model_parameters: negative count {n}")
  value, k = float(n), 0
  while k < 3 and math.floor(value + 0.5) >= 1000:
    value /= 1000.0
    k += 1
  return f"{math.floor(value + 0.5)}{('', 'K', 'M', 'B')[k]}"


def check_metadata(metadata: Mapping, source: str = "submission metadata") -> dict:
  """The metadata fields normalised for the proto (an int num_model_parameters is formatted); one-line errors."""
  md = dict(metadata)
  unknown = sorted(set(md) - set(METADATA_FIELDS))
  if unknown:
    raise UserError(f"{source}: unknown field {unknown[0]}")
  out = {}
  for k in METADATA_FIELDS:
    v = md.get(k)
    if k in _BOOL_FIELDS:
      if not isinstance(v, (bool, np.bool_)):
        raise UserError(f"{source}: field {k} must be true or false, got {v!r}")
      out[k] = bool(v)
    elif k in _LIST_FIELDS:
      v = [] if v is None else ([v] if isinstance(v, str) else list(v))
      out[k] = [str(x) for x in v]
    elif k == "num_model_parameters":
      if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        v = format_num_params(int(v))
      if not isinstance(v, str) or not re.fullmatch(r"\d+[KMB]?", v):
        raise UserError(f"{source}: field num_model_parameters must be an integer plus an optional "
                        f"K/M/B suffix (e.g. 200K), got {v!r}")
      out[k] = v
    else:
      out[k] = "" if v is None else str(v)
  for k in _REQUIRED_TEXT:
    if not out[k].strip():
      raise UserError(f"{source}: field {k} is empty (fill it in or pass --set {k}=...)")
  if not out["authors"]:
    raise UserError(f"{source}: field authors is empty")
  if out["uses_public_model_pretraining"] and not out["public_model_names"]:
    raise UserError(f"{source}: field public_model_names is empty but uses_public_model_pretraining is true")
  return out


def _scenario_rollouts(rollouts: Mapping[str, np.ndarray], i: int):
  from waymo_open_dataset.protos import sim_agents_submission_pb2 as sub

  oid = np.asarray(rollouts["object_id"][i])
  keep = oid >= 0
  ids = [int(v) for v in oid[keep]]
  arrs = [np.asarray(rollouts[k][i], np.float32)[:, keep] for k in ROLLOUT_KEYS]
  scenes = []
  for r in range(arrs[0].shape[0]):
    cx, cy, cz, ch = (a[r].tolist() for a in arrs)
    scenes.append(sub.JointScene(simulated_trajectories=[
        sub.SimulatedTrajectory(center_x=cx[a], center_y=cy[a], center_z=cz[a], heading=ch[a], object_id=ids[a])
        for a in range(len(ids))]))
  return sub.ScenarioRollouts(scenario_id=str(rollouts["scenario_id"][i]), joint_scenes=scenes)


def _atomic_write_bytes(path: str, data: bytes) -> None:
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "wb") as f:
    f.write(data)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def shard_names(num_shards: int, base: str = SHARD_BASENAME) -> list[str]:
  return [f"{base}-{k:05d}-of-{num_shards:05d}" for k in range(num_shards)]


def write_submission(rollouts: Mapping[str, np.ndarray], metadata: Mapping, out_path: str,
                     scenarios_per_shard: int = 100, progress: bool = True) -> list[str]:
  """Writes the rollouts as `SimAgentsChallengeSubmission` shards; returns the paths written.

  `metadata` holds the fields of METADATA_FIELDS (`num_model_parameters` as a string like "7M" or an int).
  out_path:
    `X.tar.gz`: the tarball of shards `submission.binproto-NNNNN-of-NNNNN` with bare member names;
    `X.binproto`: that single file when one shard suffices, else shards `X.binproto-NNNNN-of-NNNNN`;
    anything else: a directory that receives the `submission.binproto-NNNNN-of-NNNNN` shards.
  Every file is written atomically (temporary name, then rename). Validate with `validate_rollouts` first.
  """
  from waymo_open_dataset.protos import sim_agents_submission_pb2 as sub

  _check_layout(rollouts)
  md = check_metadata(metadata)
  if scenarios_per_shard < 1:
    raise UserError(f"scenarios_per_shard: must be >= 1, got {scenarios_per_shard}")
  S = int(np.shape(rollouts["x"])[0])
  if S == 0:
    raise UserError("rollouts: no scenarios to write")
  n_shards = -(-S // scenarios_per_shard)
  out_path = os.fspath(out_path)

  def shards() -> Iterable[bytes]:
    bar = tqdm(total=S, desc="submission", unit="scenario", disable=not progress, leave=False)
    for k in range(n_shards):
      msg = sub.SimAgentsChallengeSubmission(submission_type=sub.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION,
                                             **md)
      for i in range(k * scenarios_per_shard, min(S, (k + 1) * scenarios_per_shard)):
        msg.scenario_rollouts.append(_scenario_rollouts(rollouts, i))
        bar.update(1)
      data = msg.SerializeToString()
      if len(data) > _MAX_SHARD_BYTES:
        raise UserError(f"{out_path}: shard {k} is {len(data)} bytes, over the 2 GiB protobuf limit; "
                        "use fewer scenarios per shard")
      yield data
    bar.close()

  if out_path.endswith(".tar.gz"):
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
      raise FileNotFoundError(f"{out_path}: directory {parent} does not exist")
    tmp = f"{out_path}.tmp-{os.getpid()}"
    try:
      with tarfile.open(tmp, "w:gz") as tar:
        for name, data in zip(shard_names(n_shards), shards()):
          info = tarfile.TarInfo(name=name)  # bare name: the archive root
          info.size = len(data)
          info.mode = 0o644
          tar.addfile(info, io.BytesIO(data))
      os.replace(tmp, out_path)
    finally:
      if os.path.exists(tmp):
        os.remove(tmp)
    return [out_path]
  if out_path.endswith(".binproto"):
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
      raise FileNotFoundError(f"{out_path}: directory {parent} does not exist")
    names = [out_path] if n_shards == 1 else shard_names(n_shards, out_path)
  else:
    os.makedirs(out_path, exist_ok=True)
    names = [os.path.join(out_path, n) for n in shard_names(n_shards)]
  for name, data in zip(names, shards()):
    _atomic_write_bytes(name, data)
  return names


def _iter_submission_blobs(path) -> Iterable[tuple[str, bytes]]:
  """(name, bytes) of every shard in a binproto file, a shard set (glob or list), a directory or a .tar.gz."""
  if isinstance(path, (list, tuple)):
    for p in path:
      yield from _iter_submission_blobs(p)
    return
  path = os.fspath(path)
  if any(c in path for c in "*?[") and not os.path.exists(path):
    matches = sorted(glob.glob(path))
    if not matches:
      raise FileNotFoundError(f"{path}: no file matches")
    yield from _iter_submission_blobs(matches)
    return
  if os.path.isdir(path):
    names = sorted(n for n in os.listdir(path) if SHARD_RE.fullmatch(n))
    if not names:
      raise UserError(f"{path}: no submission.binproto shards in this directory")
    for n in names:
      with open(os.path.join(path, n), "rb") as f:
        yield os.path.join(path, n), f.read()
    return
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such file")
  if tarfile.is_tarfile(path):
    with tarfile.open(path, "r:*") as tar:
      members = [m for m in tar.getmembers() if m.isfile() and SHARD_RE.fullmatch(os.path.basename(m.name))]
      if not members:
        raise UserError(f"{path}: no member named like submission.binproto[-NNNNN-of-NNNNN]")
      for m in sorted(members, key=lambda m: m.name):
        yield f"{path}:{m.name}", tar.extractfile(m).read()
    return
  with open(path, "rb") as f:
    yield path, f.read()


def _parse_shard(name: str, data: bytes):
  from waymo_open_dataset.protos import sim_agents_submission_pb2 as sub

  msg = sub.SimAgentsChallengeSubmission()
  try:
    msg.ParseFromString(data)
  except Exception as e:  # protobuf DecodeError (also for missing required fields)
    raise UserError(f"{name}: not a SimAgentsChallengeSubmission ({' '.join(str(e).split())})") from None
  return msg


def read_submission_metadata(path) -> dict:
  """The metadata fields of the first shard (as written by `write_submission`)."""
  for name, data in _iter_submission_blobs(path):
    msg = _parse_shard(name, data)
    out = {}
    for k in METADATA_FIELDS:
      v = getattr(msg, k)
      out[k] = list(v) if k in _LIST_FIELDS else v
    return out
  raise UserError(f"{path}: empty submission")


def read_submission(path) -> dict[str, np.ndarray]:
  """Reads a submission (one binproto, shards by glob/list/directory, or the .tar.gz) into the rollout layout.

  Agents keep the file order; A is the largest agent count; padding rows have object_id -1 and zeros.
  """
  per = []  # (scenario_id, ids [A], arrays [4, R, A, T])
  seen = {}
  for name, data in _iter_submission_blobs(path):
    msg = _parse_shard(name, data)
    for sr in msg.scenario_rollouts:
      if sr.scenario_id in seen:
        raise UserError(f"{name}: scenario {sr.scenario_id} also appears in {seen[sr.scenario_id]}")
      seen[sr.scenario_id] = name
      if not sr.joint_scenes:
        raise UserError(f"{name}: scenario {sr.scenario_id} has no joint scenes")
      ids0 = [t.object_id for t in sr.joint_scenes[0].simulated_trajectories]
      try:
        arr = np.asarray([[[t.center_x, t.center_y, t.center_z, t.heading] for t in js.simulated_trajectories]
                          for js in sr.joint_scenes], np.float32)  # [R, A, 4, T]
      except ValueError:
        raise UserError(f"{name}: scenario {sr.scenario_id}: trajectories of unequal length or agent count") from None
      for r, js in enumerate(sr.joint_scenes):
        if [t.object_id for t in js.simulated_trajectories] != ids0:
          raise UserError(f"{name}: scenario {sr.scenario_id}: joint scene {r} has other agents than joint scene 0")
      if arr.ndim != 4:
        arr = arr.reshape(len(sr.joint_scenes), len(ids0), 4, -1)
      per.append((sr.scenario_id, np.asarray(ids0, np.int64), arr))
  if not per:
    raise UserError(f"{path}: no scenario rollouts in the submission")
  R, T = per[0][2].shape[0], per[0][2].shape[3]
  for sid, _, arr in per:
    if arr.shape[0] != R or arr.shape[3] != T:
      raise UserError(f"{path}: scenario {sid} has {arr.shape[0]} rollouts of {arr.shape[3]} steps, "
                      f"scenario {per[0][0]} has {R} of {T}")
  S, A = len(per), max(p[1].shape[0] for p in per)
  out = {k: np.zeros((S, R, A, T), np.float32) for k in ROLLOUT_KEYS}
  oid = np.full((S, A), -1, np.int64)
  for i, (sid, ids, arr) in enumerate(per):
    n = ids.shape[0]
    oid[i, :n] = ids
    for j, k in enumerate(ROLLOUT_KEYS):
      out[k][i, :, :n] = arr[:, :, j]
  out["object_id"] = oid
  out["scenario_id"] = np.asarray([p[0] for p in per])
  return out


def load_rollouts_npz(path: str, n_steps: int | None = N_STEPS) -> dict[str, np.ndarray]:
  """Loads a rollouts `.npz` (the project's layout): the one reader of these files (bin/evaluate,
  bin/export_submission, bin/visualize, the official bridge).

  One-line `UserError`s name the file and the field: not a zip, a member that is damaged or truncated
  (CRC, zlib, .npy header), missing fields, shapes that disagree, a time axis other than `n_steps`
  (80: 8 s at 10 Hz; None accepts any).
  """
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such rollouts file")
  damaged = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)
  try:
    z = np.load(path, allow_pickle=False)
  except damaged as e:
    raise UserError(f"{path}: not a rollouts .npz ({type(e).__name__}: {' '.join(str(e).split())})") from None
  if not isinstance(z, np.lib.npyio.NpzFile):
    raise UserError(f"{path}: is a single .npy array, not a rollouts .npz archive")
  d = {}
  with z:
    for k in z.files:
      try:
        d[k] = z[k]
      except damaged as e:
        raise UserError(f"{path}: field {k} cannot be read, the file is damaged or truncated "
                        f"({type(e).__name__}: {' '.join(str(e).split())})") from None
  _check_layout(d, where=path)
  T = np.shape(d["x"])[3]
  if n_steps is not None and T != n_steps:
    raise UserError(f"{path}: field x has {T} steps on its time axis (shape {list(np.shape(d['x']))}), "
                    f"want {n_steps} (8 s at 10 Hz after the current step)")
  return d


def save_rollouts_npz(path: str, rollouts: Mapping[str, np.ndarray]) -> None:
  """Writes the rollout layout to `path` atomically (uncompressed .npz)."""
  _check_layout(rollouts)
  d = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(dir=d, prefix=os.path.basename(path) + ".tmp-", suffix=".npz")
  os.close(fd)
  try:
    np.savez(tmp, **{k: np.asarray(rollouts[k]) for k in (*ROLLOUT_KEYS, "object_id", "scenario_id")})
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
