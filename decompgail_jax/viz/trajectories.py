"""What the renderer draws: agent boxes over time, from a logged scenario or a rollout file.

A rollout file is the project's `.npz` layout (S scenarios, R rollouts, A agents, F = 80 future steps):
  x, y, z, heading: float32 [S, R, A, F]
  object_id:        int64 [S, A], -1 for padding
  scenario_id:      str [S]
  any other array shaped [S, R, A, K] with F % K == 0 (e.g. `reward` [S, R, A, 16]): a per-agent scalar,
  held for F // K steps each (K = 16 is one value per 0.5 s motion token).
Rollout step f is scenario step `current_time_index + 1 + f`. Agents are matched to the scenario's
tracks by object id.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from decompgail_jax.data.scenario import Scenario
from decompgail_jax.errors import UserError

_REQUIRED = ("x", "y", "z", "heading", "object_id", "scenario_id")


@dataclasses.dataclass(frozen=True)
class Trajectories:
  """Agent boxes over the drawn steps, rows aligned with the scenario's tracks.

  Attributes (A tracks, T drawn steps):
    x, y, heading: float64 [A, T].
    valid: bool [A, T].
    length, width: float64 [A] (box size at the current step, or the first valid step).
    object_type: int32 [A]; object_id: int64 [A]; is_sdc: bool [A].
  """
  x: np.ndarray
  y: np.ndarray
  heading: np.ndarray
  valid: np.ndarray
  length: np.ndarray
  width: np.ndarray
  object_type: np.ndarray
  object_id: np.ndarray
  is_sdc: np.ndarray

  @property
  def num_steps(self) -> int:
    return int(self.x.shape[1])


@dataclasses.dataclass(frozen=True)
class Rollouts:
  """A loaded rollout file (see the module docstring for shapes); `scalars` maps name -> [S, R, A, K]."""
  path: str
  x: np.ndarray
  y: np.ndarray
  z: np.ndarray
  heading: np.ndarray
  object_id: np.ndarray
  scenario_id: np.ndarray
  scalars: dict

  @property
  def num_scenarios(self) -> int:
    return int(self.x.shape[0])

  @property
  def num_rollouts(self) -> int:
    return int(self.x.shape[1])

  def index_of(self) -> dict[str, int]:
    return {str(s): i for i, s in enumerate(self.scenario_id)}


def _box_size(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
  """Length and width per track at the current step, else at the first valid step (else 0)."""
  tr = scenario.tracks
  valid = tr.valid
  cur = scenario.current_time_index
  first = np.argmax(valid, axis=1)
  col = np.where(valid[:, cur], cur, first)
  rows = np.arange(tr.num_tracks)
  return tr.length[rows, col].astype(np.float64), tr.width[rows, col].astype(np.float64)


def drawn_steps(scenario: Scenario, future_steps: int = 80) -> int:
  """Steps drawn for a scenario: its log, extended to hold `future_steps` after the current step."""
  return max(scenario.num_steps, scenario.current_time_index + 1 + future_steps)


def logged_trajectories(scenario: Scenario, num_steps: int | None = None) -> Trajectories:
  """The logged tracks, padded with invalid steps up to `num_steps` (default: the log's length)."""
  tr = scenario.tracks
  T0 = scenario.num_steps
  T = T0 if num_steps is None else int(num_steps)

  def pad(a, fill):
    out = np.full((tr.num_tracks, T), fill, dtype=a.dtype)
    n = min(T, T0)
    out[:, :n] = a[:, :n]
    return out

  length, width = _box_size(scenario)
  return Trajectories(x=pad(tr.x, 0.0), y=pad(tr.y, 0.0), heading=pad(tr.heading, 0.0), valid=pad(tr.valid, False),
                      length=length, width=width, object_type=tr.object_type.astype(np.int32),
                      object_id=tr.object_id.astype(np.int64), is_sdc=tr.is_sdc.copy())


def load_rollouts(path: str | os.PathLike) -> Rollouts:
  """Reads and checks a rollout `.npz` (`submission.load_rollouts_npz`: one-line errors naming the field)."""
  from decompgail_jax.submission import load_rollouts_npz

  path = str(path)
  arrays = load_rollouts_npz(path)
  S, R, A, F = arrays["x"].shape
  scalars = {}
  for k, v in arrays.items():
    if k in _REQUIRED:
      continue
    if v.ndim == 4 and v.shape[:3] == (S, R, A) and v.shape[3] > 0 and F % v.shape[3] == 0:
      scalars[k] = v.astype(np.float64)
  return Rollouts(path=path, x=arrays["x"].astype(np.float64), y=arrays["y"].astype(np.float64),
                  z=arrays["z"].astype(np.float64), heading=arrays["heading"].astype(np.float64),
                  object_id=arrays["object_id"].astype(np.int64), scenario_id=arrays["scenario_id"].astype(str),
                  scalars=scalars)


def _rows_for(scenario: Scenario, rollouts: Rollouts, s: int) -> tuple[np.ndarray, np.ndarray]:
  """(rollout agent slots, scenario track rows) of the real agents of rollout scenario `s`."""
  ids = rollouts.object_id[s]
  slots = np.nonzero(ids >= 0)[0]
  row_of = {int(i): r for r, i in enumerate(scenario.tracks.object_id)}
  missing = [int(ids[k]) for k in slots if int(ids[k]) not in row_of]
  if missing:
    raise UserError(f"{rollouts.path}: object_id {missing[0]} of scenario {rollouts.scenario_id[s]} "
                    f"(index {s}) is not a track of that scenario")
  rows = np.asarray([row_of[int(ids[k])] for k in slots], np.int64)
  return slots, rows


def simulated_trajectories(scenario: Scenario, rollouts: Rollouts, s: int, r: int) -> Trajectories:
  """Rollout `r` of rollout scenario `s` as rows of the scenario's tracks.

  History steps (up to the current step) are the log; later steps are the rollout. Tracks that
  the rollout does not simulate are invalid at every step.
  """
  F = rollouts.x.shape[3]
  cur = scenario.current_time_index
  T = max(scenario.num_steps, cur + 1 + F)
  log = logged_trajectories(scenario, T)
  slots, rows = _rows_for(scenario, rollouts, s)
  x, y, h = np.zeros_like(log.x), np.zeros_like(log.y), np.zeros_like(log.heading)
  valid = np.zeros_like(log.valid)
  x[rows, :cur + 1], y[rows, :cur + 1] = log.x[rows, :cur + 1], log.y[rows, :cur + 1]
  h[rows, :cur + 1], valid[rows, :cur + 1] = log.heading[rows, :cur + 1], log.valid[rows, :cur + 1]
  fut = slice(cur + 1, cur + 1 + F)
  x[rows, fut], y[rows, fut] = rollouts.x[s, r, slots], rollouts.y[s, r, slots]
  h[rows, fut] = rollouts.heading[s, r, slots]
  valid[rows, fut] = True
  return dataclasses.replace(log, x=x, y=y, heading=h, valid=valid)


def scalar_per_step(scenario: Scenario, rollouts: Rollouts, s: int, r: int, key: str) -> np.ndarray:
  """float64 [A_tracks, T]: the scalar `key` of rollout (s, r) held over its steps; NaN elsewhere."""
  if key not in rollouts.scalars:
    raise UserError(f"{rollouts.path}: field {key} is missing or not shaped [S, R, A, K] "
                    f"(per-agent scalars: {sorted(rollouts.scalars) or 'none'})")
  F = rollouts.x.shape[3]
  cur = scenario.current_time_index
  T = max(scenario.num_steps, cur + 1 + F)
  slots, rows = _rows_for(scenario, rollouts, s)
  v = rollouts.scalars[key][s, r]                       # [A, K]
  K = v.shape[-1]
  per_step = np.repeat(v[slots], F // K, axis=-1)       # [n, F]
  out = np.full((scenario.tracks.num_tracks, T), np.nan)
  out[rows, cur + 1:cur + 1 + F] = per_step
  return out
