"""Fixed-time two-group signal plans (optional protected left arrows) and their per-step lane states.

States are TrafficSignalLaneState values. A cycle runs, for group 0 then group 1: a protected left
arrow phase (ARROW_GO, ARROW_CAUTION) where the group has arrow lanes, the through green (GO; arrow
lanes show a permissive GO), amber (CAUTION) and an all-red clearance. Everything else is STOP
(ARROW_STOP on arrow lanes). A random cycle offset makes some 9 s windows change phase.
"""
from __future__ import annotations

import dataclasses

import numpy as np

ARROW_STOP, ARROW_CAUTION, ARROW_GO, STOP, CAUTION, GO = 1, 2, 3, 4, 5, 6
RED_STATES = (ARROW_STOP, STOP, 7)
# Interval kinds.
_LEFT_GO, _LEFT_AMBER, _GREEN, _AMBER, _ALL_RED = range(5)


@dataclasses.dataclass(frozen=True)
class SignalPlan:
  """A fixed-time plan for the S controlled lanes of one junction.

  Attributes:
    group: i32 [S] phase group (0 or 1) of each controlled lane; arrow: bool [S].
    ends: f64 [K] end time (s) of each interval within the cycle; kinds, groups: i32 [K].
    offset: f64 [] seconds added to the clock before taking it modulo the cycle.
  """
  group: np.ndarray
  arrow: np.ndarray
  ends: np.ndarray
  kinds: np.ndarray
  groups: np.ndarray
  offset: float

  @property
  def cycle(self) -> float:
    return float(self.ends[-1]) if self.ends.size else 1.0


def make_plan(group: np.ndarray, arrow: np.ndarray, rng: np.random.Generator) -> SignalPlan:
  durations, kinds, groups = [], [], []
  for g in (0, 1):
    if arrow[group == g].any():
      durations += [rng.uniform(5.0, 9.0), 3.0]
      kinds += [_LEFT_GO, _LEFT_AMBER]
      groups += [g, g]
    durations += [rng.uniform(8.0, 22.0), rng.uniform(3.0, 4.0), rng.uniform(1.0, 2.0)]
    kinds += [_GREEN, _AMBER, _ALL_RED]
    groups += [g, g, g]
  ends = np.cumsum(durations)
  return SignalPlan(group=np.asarray(group, np.int32), arrow=np.asarray(arrow, bool), ends=ends,
                    kinds=np.asarray(kinds, np.int32), groups=np.asarray(groups, np.int32),
                    offset=float(rng.uniform(0.0, ends[-1])))


def _interval(plan: SignalPlan, times: np.ndarray):
  tau = np.mod(np.asarray(times, np.float64) + plan.offset, plan.cycle)
  k = np.minimum(np.searchsorted(plan.ends, tau, side="right"), len(plan.ends) - 1)
  start = np.where(k > 0, plan.ends[np.maximum(k - 1, 0)], 0.0)
  return k, tau - start, plan.ends[k] - start


def lane_states(plan: SignalPlan, times: np.ndarray) -> np.ndarray:
  """int32 [T, S]: the state of every controlled lane at every time (seconds)."""
  k, _, _ = _interval(plan, times)
  kind, grp = plan.kinds[k][:, None], plan.groups[k][:, None]
  mine = grp == plan.group[None, :]
  arrow = plan.arrow[None, :]
  st = np.where(arrow, ARROW_STOP, STOP)
  st = np.where(mine & (kind == _GREEN), GO, st)
  st = np.where(mine & (kind == _AMBER), CAUTION, st)
  st = np.where(mine & arrow & (kind == _LEFT_GO), ARROW_GO, st)
  st = np.where(mine & arrow & (kind == _LEFT_AMBER), ARROW_CAUTION, st)
  return st.astype(np.int32)


def walk_allowed(plan: SignalPlan | None, crosswalk_group: np.ndarray, times: np.ndarray) -> np.ndarray:
  """bool [T, C]: pedestrians may start crossing (first 60 % of the parallel green; always if unsignalised)."""
  T, C = len(times), len(crosswalk_group)
  if plan is None:
    return np.ones((T, C), bool)
  k, into, dur = _interval(plan, times)
  green = (plan.kinds[k] == _GREEN)[:, None] & (plan.groups[k][:, None] == crosswalk_group[None, :])
  early = (into < 0.6 * dur)[:, None]
  return np.where(crosswalk_group[None, :] < 0, True, green & early)
