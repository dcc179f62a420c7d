"""RolloutOutput + its Scene batch -> the project's rollout layout (the `.npz` / submission input),
or the metrics' `Rollouts` per scene.

  x, y, z, heading: float32 [S, R, A, 80]; object_id: int64 [S, A] (-1 for padding and for agents
  that were not simulated); scenario_id: str [S].

`scene_arrays` and `wosac_rollouts` are `sim.driver.rollout_scenes` conversions (one result per scene).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from decompgail_jax.data.scene import Scene
from decompgail_jax.metrics.wosac import Rollouts
from decompgail_jax.sim.rollout import RolloutOutput


def rollout_arrays(out: RolloutOutput, scenes: Scene, scenario_ids: Sequence[str],
                   keep: np.ndarray | None = None) -> dict[str, np.ndarray]:
  """The rollout layout of a batch; `keep` bool [S] drops scenes (e.g. batch padding).

  Agents that were not simulated are not written: their object_id is -1 and their poses are 0.
  """
  sim = np.asarray(out.agent_valid, bool)
  ids = np.where(sim, np.asarray(scenes.agent_id, np.int64), -1)
  d = {k: np.where(sim[:, None, :, None], np.asarray(v, np.float32), 0.0).astype(np.float32)
       for k, v in (("x", out.x), ("y", out.y), ("z", out.z), ("heading", out.heading_10hz))}
  d["object_id"] = ids
  d["scenario_id"] = np.asarray([str(s) for s in scenario_ids])
  if len(d["scenario_id"]) != sim.shape[0]:
    raise ValueError(f"{len(d['scenario_id'])} scenario ids for {sim.shape[0]} scenes")
  if keep is not None:
    keep = np.asarray(keep, bool)
    d = {k: v[keep] for k, v in d.items()}
  return d


def scene_arrays(out: RolloutOutput, scenes: Scene, scenario_ids: Sequence[str]) -> list[dict[str, np.ndarray]]:
  """`rollout_arrays` of a batch, one layout with S = 1 per scene (`concat_arrays` joins them)."""
  d = rollout_arrays(out, scenes, scenario_ids)
  return [{k: v[i:i + 1] for k, v in d.items()} for i in range(len(d["scenario_id"]))]


def wosac_rollouts(out: RolloutOutput, scenes: Scene, scenario_ids: Sequence) -> list[Rollouts]:
  """Metrics `Rollouts` [R, A, 80] per scene of a batch, in the scenes' agent order."""
  return [Rollouts(x=out.x[k], y=out.y[k], z=out.z[k], heading=out.heading_10hz[k]) for k in range(len(scenario_ids))]


def concat_arrays(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
  """Concatenates rollout layouts along S, padding the agent axis to the widest part (object_id -1)."""
  if not parts:
    raise ValueError("no rollouts to concatenate")
  A = max(p["object_id"].shape[1] for p in parts)

  def pad(k, v):
    if k == "scenario_id":
      return v
    extra = A - v.shape[2 if k != "object_id" else 1]
    if extra == 0:
      return v
    if k == "object_id":
      return np.pad(v, ((0, 0), (0, extra)), constant_values=-1)
    return np.pad(v, ((0, 0), (0, 0), (0, extra), (0, 0)))

  return {k: np.concatenate([pad(k, p[k]) for p in parts], 0) for k in parts[0]}
