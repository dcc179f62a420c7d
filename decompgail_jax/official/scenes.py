"""Small hand-built WOMD scenarios and rollout baselines for checking metrics against the official code.

`make_scenario` builds a `scenario_pb2.Scenario` (91 steps at 10 Hz, current index 10) with a
counter-clockwise road-edge loop (road on the left of the edge, as WOMD winds them), surface-street
lanes with a signalised stop point, a few vehicles moving smoothly, a pedestrian, an object that
appears after the current step (not a sim agent) and a parked car with missing history.

The rollout helpers (log_replay, constant_velocity, stand_still, noisy, adversarial) return the
project's rollout layout (a dict of numpy arrays, the `.npz` format):
  x, y, z, heading: float32 [S, R, A, 80]; object_id: int64 [S, A] (padded with -1); scenario_id: str [S].
Only numpy and the WOMD protos are used (no JAX, no TensorFlow).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from decompgail_jax.data.scenario import Scenario, parse_scenario

NUM_STEPS, CURRENT, FUTURE, DT = 91, 10, 80, 0.1
# Signal on the controlled lane: red (STOP) until this step, then GO.
RED_UNTIL = 55
STOP_X = 10.0


def _smooth_track(x0, y0, speed, heading, steps=NUM_STEPS, weave=0.0, period=60.0):
  """Positions [T] of an object moving at `speed` along `heading` with an optional lateral sine weave."""
  t = np.arange(steps) * DT
  s = speed * t
  lat = weave * np.sin(2 * np.pi * t / (period * DT))
  c, si = np.cos(heading), np.sin(heading)
  x = x0 + c * s - si * lat
  y = y0 + si * s + c * lat
  return x, y


def _headings(x, y, fallback):
  dx, dy = np.gradient(x), np.gradient(y)
  moving = np.hypot(dx, dy) > 1e-6
  return np.where(moving, np.arctan2(dy, dx), fallback)


def make_scenario(scenario_id: str = "synthetic-0", seed: int = 0, origin=(0.0, 0.0), rotation: float = 0.0):
  """A small signalised-road scenario as a `scenario_pb2.Scenario`; `origin`/`rotation` move the whole frame."""
  from waymo_open_dataset.protos import map_pb2, scenario_pb2

  rng = np.random.default_rng(seed)
  c, s = np.cos(rotation), np.sin(rotation)
  ox, oy = origin

  def tf(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return ox + c * x - s * y, oy + s * x + c * y

  sc = scenario_pb2.Scenario(scenario_id=scenario_id, current_time_index=CURRENT, sdc_track_index=0)
  sc.timestamps_seconds.extend((np.arange(NUM_STEPS) * DT).tolist())

  # Tracks: (id, type, x0, y0, speed, heading, weave, size (l, w, h), first valid step).
  v_sdc = 8.0 + rng.uniform(-0.3, 0.3)
  specs = [
      (1001, 1, -40.0, 0.0, v_sdc, 0.0, 0.0, (4.5, 2.0, 1.6), 0),
      (1002, 1, 40.0, 4.0, 6.0 + rng.uniform(-0.5, 0.5), np.pi, 0.0, (4.8, 2.1, 1.7), 0),
      (1003, 1, -55.0, 0.0, v_sdc, 0.0, 0.25, (4.2, 1.9, 1.5), 0),
      (1004, 2, -5.0, -9.0, 1.2 + rng.uniform(-0.1, 0.1), 0.0, 0.3, (0.6, 0.6, 1.8), 0),
      (1005, 1, 55.0, -4.0, 3.0, np.pi, 0.0, (4.4, 2.0, 1.6), 20),   # appears after the current step
      (1006, 1, 30.0, -6.0, 0.0, 0.0, 0.0, (4.6, 2.0, 1.6), 5),      # parked, history partly missing
  ]
  for oid, otype, x0, y0, v, h, weave, (ln, wd, ht), first in specs:
    tr = sc.tracks.add(id=oid, object_type=otype)
    x, y = _smooth_track(x0, y0, v, h, weave=weave)
    head = _headings(x, y, h)
    vx, vy = np.gradient(x) / DT, np.gradient(y) / DT
    X, Y = tf(x, y)
    VX, VY = c * vx - s * vy, s * vx + c * vy
    for t in range(NUM_STEPS):
      if t < first:
        tr.states.add(valid=False)
        continue
      tr.states.add(center_x=float(X[t]), center_y=float(Y[t]), center_z=0.8 * ht, heading=float(head[t] + rotation),
                    velocity_x=float(VX[t]), velocity_y=float(VY[t]), length=ln, width=wd, height=ht, valid=True)
  sc.tracks_to_predict.add(track_index=1)
  sc.tracks_to_predict.add(track_index=2)
  sc.tracks_to_predict.add(track_index=3)
  sc.objects_of_interest.extend([1001, 1002])

  def add_polyline(dst, xs, ys):
    X, Y = tf(xs, ys)
    for px, py in zip(X, Y):
      dst.add(x=float(px), y=float(py), z=0.0)

  # Road-edge loop, counter-clockwise (road on its left), closed (last point = first point).
  loop = [(-70.0, -12.0), (70.0, -12.0), (70.0, 12.0), (-70.0, 12.0), (-70.0, -12.0)]
  pts = []
  for (ax, ay), (bx, by) in zip(loop[:-1], loop[1:]):
    n = int(np.hypot(bx - ax, by - ay) // 5.0)
    for k in range(n):
      pts.append((ax + (bx - ax) * k / n, ay + (by - ay) * k / n))
  pts.append(loop[-1])
  mf = sc.map_features.add(id=1)
  mf.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY
  add_polyline(mf.road_edge.polyline, [p[0] for p in pts], [p[1] for p in pts])
  # A short median edge (not cyclic), far from the driven lanes.
  mf = sc.map_features.add(id=2)
  mf.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_MEDIAN
  add_polyline(mf.road_edge.polyline, np.linspace(-20.0, -40.0, 6), np.full(6, 8.5))

  # Lanes (surface street): entry lane ending at the stop point, controlled lane starting there, opposite lane.
  # All have the same point count: the official nearest-lane search adds a phantom segment to (0, 0) after
  # the last point of every shorter lane, which would capture the stop line (wosac.md 3.8).
  def add_lane(fid, xs, ys, entry=(), exit_=()):
    m = sc.map_features.add(id=fid)
    m.lane.type = map_pb2.LaneCenter.TYPE_SURFACE_STREET
    m.lane.speed_limit_mph = 25.0
    add_polyline(m.lane.polyline, xs, ys)
    m.lane.entry_lanes.extend(entry)
    m.lane.exit_lanes.extend(exit_)

  add_lane(100, np.linspace(-68.0, STOP_X, 40), np.zeros(40), exit_=(101,))
  add_lane(101, np.linspace(STOP_X, 68.0, 40), np.zeros(40), entry=(100,))
  add_lane(102, np.linspace(68.0, -68.0, 40), np.full(40, 4.0))

  sx, sy = tf([STOP_X], [0.0])
  for t in range(NUM_STEPS):
    dms = sc.dynamic_map_states.add()
    state = map_pb2.TrafficSignalLaneState.LANE_STATE_STOP if t < RED_UNTIL else map_pb2.TrafficSignalLaneState.LANE_STATE_GO
    ls = dms.lane_states.add(lane=101, state=state)
    ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = float(sx[0]), float(sy[0]), 0.0
  return sc


def sim_agent_index(sc: Scenario) -> np.ndarray:
  """int [N]: indices of the sim agents (tracks valid at the current step), in track order."""
  return np.nonzero(sc.tracks.valid[:, sc.current_time_index])[0]


def _stack(scenarios: Sequence[Scenario], per_scenario: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
  """Packs per-scenario [R, N, 80, 4] float arrays into the padded rollout layout."""
  S = len(scenarios)
  R = per_scenario[0].shape[0]
  A = max(p.shape[1] for p in per_scenario)
  out = {k: np.zeros((S, R, A, FUTURE), np.float32) for k in ("x", "y", "z", "heading")}
  oid = np.full((S, A), -1, np.int64)
  for i, (sc, p) in enumerate(zip(scenarios, per_scenario)):
    n = p.shape[1]
    for j, k in enumerate(("x", "y", "z", "heading")):
      out[k][i, :, :n] = p[..., j]
    oid[i, :n] = sc.tracks.object_id[sim_agent_index(sc)]
  out["object_id"] = oid
  out["scenario_id"] = np.asarray([sc.scenario_id for sc in scenarios])
  return out


def _log_future(sc: Scenario) -> np.ndarray:
  """float64 [N, 80, 4]: the logged future (x, y, z, heading) of the sim agents, invalid steps as stored."""
  idx = sim_agent_index(sc)
  tr, cur = sc.tracks, sc.current_time_index
  sl = slice(cur + 1, cur + 1 + FUTURE)
  return np.stack([tr.x[idx, sl], tr.y[idx, sl], tr.z[idx, sl], tr.heading[idx, sl]], -1)


def log_replay(scenarios: Sequence[Scenario], num_rollouts: int = 32) -> dict[str, np.ndarray]:
  """Every rollout is the logged future."""
  return _stack(scenarios, [np.repeat(_log_future(sc)[None], num_rollouts, 0) for sc in scenarios])


def constant_velocity(scenarios: Sequence[Scenario], num_rollouts: int = 32) -> dict[str, np.ndarray]:
  """Every rollout continues the current velocity and heading (identical rollouts)."""
  per = []
  for sc in scenarios:
    idx, cur, tr = sim_agent_index(sc), sc.current_time_index, sc.tracks
    t = np.arange(1, FUTURE + 1) * DT
    fut = np.stack([tr.x[idx, cur, None] + tr.vx[idx, cur, None] * t, tr.y[idx, cur, None] + tr.vy[idx, cur, None] * t,
                    np.repeat(tr.z[idx, cur, None], FUTURE, 1), np.repeat(tr.heading[idx, cur, None], FUTURE, 1)], -1)
    per.append(np.repeat(fut[None], num_rollouts, 0))
  return _stack(scenarios, per)


def stand_still(scenarios: Sequence[Scenario], num_rollouts: int = 32) -> dict[str, np.ndarray]:
  """Every rollout holds the current (step-10) pose for all 80 steps (identical rollouts)."""
  per = []
  for sc in scenarios:
    idx, cur, tr = sim_agent_index(sc), sc.current_time_index, sc.tracks
    now = np.stack([tr.x[idx, cur], tr.y[idx, cur], tr.z[idx, cur], tr.heading[idx, cur]], -1)  # [N, 4]
    per.append(np.broadcast_to(now[None, :, None], (num_rollouts, len(idx), FUTURE, 4)))
  return _stack(scenarios, per)


def noisy(scenarios: Sequence[Scenario], seed: int = 0, num_rollouts: int = 32, sigma_xy: float = 0.5,
          sigma_heading: float = 0.05, speed_jitter: float = 0.15) -> dict[str, np.ndarray]:
  """The log future, time-warped by a per-rollout speed factor, plus smooth random-walk noise."""
  rng = np.random.default_rng(seed)
  per = []
  for sc in scenarios:
    log = _log_future(sc)
    cur, idx, tr = sc.current_time_index, sim_agent_index(sc), sc.tracks
    p0 = np.stack([tr.x[idx, cur], tr.y[idx, cur]], -1)
    out = np.repeat(log[None], num_rollouts, 0).copy()
    for r in range(num_rollouts):
      f = 1.0 + rng.uniform(-speed_jitter, speed_jitter, size=(len(idx), 1, 1))
      disp = (log[:, :, :2] - p0[:, None]) * f
      walk = np.cumsum(rng.normal(0, sigma_xy / np.sqrt(FUTURE), size=(len(idx), FUTURE, 2)), 1)
      out[r, :, :, :2] = p0[:, None] + disp + walk
      out[r, :, :, 3] += np.cumsum(rng.normal(0, sigma_heading / np.sqrt(FUTURE), size=(len(idx), FUTURE)), 1)
    per.append(out)
  return _stack(scenarios, per)


def adversarial(scenarios: Sequence[Scenario], num_rollouts: int = 32) -> dict[str, np.ndarray]:
  """Log replay except for designed failures in some rollouts, cycling over:
  0: the follower (or another car) merges onto the SDC's path from future step 30 on (collision),
  1: the SDC drifts off the road (off-road), 2: the SDC runs 1.6x faster along its path, through the red
  light and, near the end, out of the road loop,
  3: the pedestrian jumps onto the SDC's path from future step 40 on (collision); 4: the log."""
  per = []
  for sc in scenarios:
    log = _log_future(sc)
    ids = list(sc.tracks.object_id[sim_agent_index(sc)])
    sdc = ids.index(sc.tracks.object_id[sc.sdc_track_index])
    out = np.repeat(log[None], num_rollouts, 0).copy()
    cur, idx, tr = sc.current_time_index, sim_agent_index(sc), sc.tracks
    p0 = np.stack([tr.x[idx, cur], tr.y[idx, cur]], -1)
    ramp = np.linspace(0.0, 1.0, FUTURE)
    for r in range(num_rollouts):
      kind = r % 5
      if kind == 0 and len(ids) > 2:       # follower merges into the SDC from step 40 on
        other = 2 if sdc != 2 else 1
        w = np.clip((np.arange(FUTURE) - 30) / 10.0, 0.0, 1.0)[:, None]
        out[r, other, :, :2] = (1 - w) * log[other, :, :2] + w * log[sdc, :, :2]
      elif kind == 1:                     # lateral drift of 25 m (past the road edge) in the local left direction
        h = tr.heading[idx[sdc], cur]
        left = np.array([-np.sin(h), np.cos(h)])
        out[r, sdc, :, :2] = log[sdc, :, :2] - 25.0 * ramp[:, None] * left
      elif kind == 2:                     # 1.6x faster along the log path: reaches the stop line while red
        disp = log[sdc, :, :2] - p0[sdc]
        out[r, sdc, :, :2] = p0[sdc] + 1.6 * disp
      elif kind == 3 and len(ids) > 3:    # the pedestrian jumps onto the SDC's future position at step 50
        ped = [i for i, a in enumerate(idx) if tr.object_type[a] == 2]
        if ped:
          out[r, ped[0], 40:, :2] = log[sdc, 40:, :2]
    per.append(out)
  return _stack(scenarios, per)


def parse_all(protos) -> list[Scenario]:
  """Parses `scenario_pb2.Scenario` protos into numpy `Scenario`s."""
  return [parse_scenario(p) for p in protos]
