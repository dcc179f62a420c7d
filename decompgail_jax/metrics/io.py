"""Reading rollout files into the project's layout and matching them to scenes.

Files: the project's `.npz` (x, y, z, heading f32 [S, R, A, 80], object_id i64 [S, A] padded with -1,
scenario_id str [S]) or a WOSAC submission (one binproto, `*.binproto-NNNNN-of-NNNNN` shards as a
glob, list or directory, or the `.tar.gz`); the parsing itself lives in `decompgail_jax.submission`.
`match_rollouts` reorders one scenario's agents into a scene's `agent_id` order.
"""
from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from decompgail_jax.errors import UserError
from decompgail_jax.metrics.wosac import Rollouts
from decompgail_jax.submission import ROLLOUT_KEYS, load_rollouts_npz, read_submission


def read_rollouts(path) -> dict[str, np.ndarray]:
  """Reads an `.npz` or a WOSAC submission into the rollout layout (a dict of numpy arrays)."""
  p = os.fspath(path) if not isinstance(path, (list, tuple)) else None
  if p is not None and p.endswith(".npz"):
    return load_rollouts_npz(p)
  return read_submission(path)


def index_by_scenario(rollouts: Mapping[str, np.ndarray], source: str = "rollouts") -> dict[str, int]:
  """scenario_id -> row of the layout; duplicate ids are a one-line error."""
  out = {}
  for i, sid in enumerate(np.asarray(rollouts["scenario_id"]).tolist()):
    sid = str(sid)
    if sid in out:
      raise UserError(f"{source}: scenario {sid} appears twice")
    out[sid] = i
  return out


def match_rollouts(rollouts: Mapping[str, np.ndarray], row: int, agent_id: np.ndarray, agent_mask: np.ndarray,
                   scenario_id: str, source: str = "rollouts") -> Rollouts:
  """The rollouts of one scenario in the scene's agent order: `Rollouts` of f32 [R, A, 80] numpy arrays.

  Every sim agent of the scene must be in the file and every agent of the file must be a sim agent
  (one-line `UserError` naming the scenario and the agent otherwise). Padding agents get zeros.
  """
  ids = np.asarray(rollouts["object_id"][row], np.int64)
  real = ids >= 0
  file_ids = ids[real]
  uniq, counts = np.unique(file_ids, return_counts=True)
  if np.any(counts > 1):
    raise UserError(f"{source}: scenario {scenario_id}: object_id {int(uniq[counts > 1][0])} appears twice")
  scene_ids = np.asarray(agent_id, np.int64)[np.asarray(agent_mask, bool)]
  missing = np.setdiff1d(scene_ids, file_ids)
  if missing.size:
    raise UserError(f"{source}: scenario {scenario_id}: sim agent {int(missing[0])} has no rollout "
                    f"({missing.size} missing)")
  extra = np.setdiff1d(file_ids, scene_ids)
  if extra.size:
    raise UserError(f"{source}: scenario {scenario_id}: object_id {int(extra[0])} is not a sim agent "
                    "(not valid at the current step)")
  where = {int(o): j for j, o in enumerate(ids.tolist()) if o >= 0}
  A = len(agent_id)
  src = np.asarray([where.get(int(o), -1) if m else -1 for o, m in zip(np.asarray(agent_id).tolist(),
                                                                        np.asarray(agent_mask).tolist())])
  out = {}
  for k in ROLLOUT_KEYS:
    v = np.asarray(rollouts[k][row], np.float32)  # [R, A_file, 80]
    g = v[:, np.maximum(src, 0)]
    g[:, src < 0] = 0.0
    if not np.all(np.isfinite(g)):
      raise UserError(f"{source}: scenario {scenario_id}: field {k} has non-finite values")
    out[k] = g.reshape(v.shape[0], A, v.shape[2])
  return Rollouts(**out)
