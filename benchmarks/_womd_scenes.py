"""Synthetic scenes at WOMD sizes and density, made in numpy (no protos, no cache): a street grid with
lanes, kerbs, signals and agents driving along the lanes, as one model- and metric-ready `Scene`.

  womd_scene(rng, Fill(), index)        # one Scene padded to Fill's maxima
  noisy_futures(scene, rollouts, rng)   # `Rollouts` [R, A, 80]: the logged future plus a smooth walk

The default `Fill` is a large WOMD scene in a cache made with configs/data_womd.py: every slot of
the 128 agents and 4096 map tokens real (the model's cost is that of the padded sizes anyway), and
the metric inputs of `benchmarks/metrics.py`'s 128-agent scenario (8000 road-edge and 16000 lane
points, 24 signalised lanes) inside the data config's maxima.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from decompgail_jax.data.scene import CURRENT_INDEX, NUM_FUTURE, NUM_STEPS, Scene, scene_shapes

HALF_ROAD = 7.0  # kerb offset from a street's centre line (m)
LANE_OFFSETS = (-5.25, -1.75, 1.75, 5.25)  # two lanes per direction
PIECE_M = 25.0  # lane pieces (one lane feature each), as WOMD cuts lanes at junctions


@dataclasses.dataclass(frozen=True)
class Fill:
  """Array sizes (`max_*`, configs/data_womd.py's) and how much of each is real."""
  max_agents: int = 128
  max_map_tokens: int = 4096
  max_edge_points: int = 32768
  max_lane_points: int = 32768
  max_signal_lanes: int = 64
  agents: int = 128
  map_tokens: int = 4096
  edge_points: int = 8000
  lane_points: int = 16000
  signals: int = 24
  eval_agents: int = 9  # the SDC and 8 tracks to predict
  streets: int = 4  # per axis, over [-extent, extent]
  extent: float = 150.0

  def __post_init__(self):
    for real, cap in (("agents", "max_agents"), ("map_tokens", "max_map_tokens"), ("edge_points", "max_edge_points"),
                      ("lane_points", "max_lane_points"), ("signals", "max_signal_lanes")):
      if not 0 < getattr(self, real) <= getattr(self, cap):
        raise ValueError(f"Fill: {real}={getattr(self, real)} must be in 1..{cap}={getattr(self, cap)}")


def _lines(f: Fill):
  """(lanes, kerbs): lists of (start xy, end xy) straight segments of the grid."""
  centers = np.linspace(-0.7 * f.extent, 0.7 * f.extent, f.streets)
  lanes, kerbs = [], []
  for c in centers:
    for off in LANE_OFFSETS:
      sgn = 1.0 if off < 0 else -1.0  # right-hand traffic
      for k in np.arange(-f.extent, f.extent, PIECE_M):
        a, b = (k, k + PIECE_M) if sgn > 0 else (k + PIECE_M, k)
        lanes.append(((a, c + off), (b, c + off)))
        lanes.append(((c - off, a), (c - off, b)))
  cuts = np.concatenate([[-f.extent], np.ravel([[c - HALF_ROAD, c + HALF_ROAD] for c in centers]), [f.extent]])
  for c in centers:
    for a, b in cuts.reshape(-1, 2):
      kerbs += [((a, c - HALF_ROAD), (b, c - HALF_ROAD)), ((b, c + HALF_ROAD), (a, c + HALF_ROAD)),
                ((c + HALF_ROAD, a), (c + HALF_ROAD, b)), ((c - HALF_ROAD, b), (c - HALF_ROAD, a))]
  return lanes, kerbs


def _sample(segments, total: int, least: int = 0):
  """`total` points spread over the segments by length, at least `least` on each:
  (xy [total, 2], segment index [total])."""
  seg = np.asarray(segments, np.float64)  # [S, 2, 2]
  if least * len(seg) > total:
    raise ValueError(f"_womd_scenes: {total} points for {len(seg)} polylines of at least {least}")
  length = np.hypot(*(seg[:, 1] - seg[:, 0]).T)
  n = np.full(len(seg), least) + np.floor((total - least * len(seg)) * length / length.sum()).astype(int)
  n[: total - n.sum()] += 1  # the rounding's remainder, < one per segment
  idx = np.repeat(np.arange(len(seg)), n)
  u = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])
  return seg[idx, 0] + u[:, None] * (seg[idx, 1] - seg[idx, 0]), idx


def womd_scene(rng: np.random.Generator, f: Fill = Fill(), index: int = 0) -> Scene:
  """One scene of `f`'s sizes on the street grid; agents and map jittered by `rng`."""
  shapes = scene_shapes(f.max_agents, f.max_map_tokens, f.max_edge_points, f.max_lane_points, f.max_signal_lanes)
  d = {k: np.zeros(s, dt) for k, (s, dt) in shapes.items()}
  for k in ("agent_id", "edge_poly", "lane_poly", "lane_id", "signal_lane_id"):
    d[k][:] = -1
  lanes, kerbs = _lines(f)
  origin = rng.uniform(-5000.0, 5000.0, 2)  # a global frame far from 0, as WOMD's

  xy, poly = _sample(kerbs, f.edge_points, 2)
  d["edge_xyz"][: f.edge_points, :2] = xy + origin
  d["edge_poly"][: f.edge_points] = poly
  xy, poly = _sample(lanes, f.lane_points, 2)
  d["lane_xyz"][: f.lane_points, :2] = xy + origin
  d["lane_poly"][: f.lane_points] = poly
  d["lane_id"][: f.lane_points] = 20000 + poly

  # Map tokens: 3-point pieces evenly along lanes and kerbs (pl_type 0 lane, 1 road edge).
  lines = lanes + kerbs
  mid, which = _sample(lines, f.map_tokens)
  seg = np.asarray(lines)[which]
  theta = np.arctan2(seg[:, 1, 1] - seg[:, 0, 1], seg[:, 1, 0] - seg[:, 0, 0])
  step = np.stack([np.cos(theta), np.sin(theta)], -1) * 1.5
  mid = mid + rng.normal(0.0, 0.05, mid.shape)
  M = f.map_tokens
  d["map_mask"][:M] = True
  d["map_pos"][:M] = (mid + origin)[:, None] + np.arange(-1, 2)[None, :, None] * step[:, None]
  d["map_theta"][:M] = theta
  is_lane = which < len(lanes)
  d["map_pl_type"][:M] = np.where(is_lane, 0, 1)
  d["map_type"][:M] = np.where(is_lane, 0, 6)
  d["map_light"][:M] = np.where(is_lane & (which < 2 * f.signals), 2 + which % 3, 0)

  # Signals on the first lane pieces, cycling stop / go; stop points at the pieces' starts.
  L = f.signals
  first = np.asarray([lanes[j][0] for j in range(L)]) + origin
  d["signal_lane_id"][:L] = 20000 + np.arange(L)
  d["signal_state"][:, :L] = np.where((np.arange(NUM_STEPS)[:, None] // 20 + np.arange(L)) % 2, 4, 6)
  d["signal_present"][:, :L] = True
  d["signal_stop"][:, :L] = first[None]

  # Agents along horizontal lanes: vehicles, every 9th a pedestrian on the pavement, every 13th a cyclist.
  A = f.agents
  lane = np.asarray(lanes)[0::2]  # horizontal pieces
  pick = lane[rng.integers(0, len(lane), A)]
  dirx = np.sign(pick[:, 1, 0] - pick[:, 0, 0])
  t = np.arange(NUM_STEPS) * 0.1
  kind = np.where(np.arange(A) % 9 == 8, 1, np.where(np.arange(A) % 13 == 12, 2, 0))
  speed = np.where(kind == 1, rng.uniform(0.8, 1.6, A), np.where(kind == 2, rng.uniform(3, 6, A),
                                                                 rng.uniform(0.0, 12.0, A)))
  x0 = pick[:, 0, 0] + dirx * rng.uniform(0.0, PIECE_M, A)
  y0 = pick[:, 0, 1] + np.where(kind == 1, dirx * 3.0, 0.0)
  wobble = 0.3 * np.sin(t[None] * rng.uniform(0.3, 1.0, A)[:, None] + np.arange(A)[:, None])
  d["agent_xyz"][:A, :, 0] = origin[0] + x0[:, None] + (dirx * speed)[:, None] * t[None]
  d["agent_xyz"][:A, :, 1] = origin[1] + y0[:, None] + wobble
  d["agent_xyz"][:A, :, 2] = 0.5
  d["agent_heading"][:A] = np.where(dirx > 0, 0.0, np.pi)[:, None]
  d["agent_vel"][:A, :, 0] = (dirx * speed)[:, None]
  box = np.asarray([(4.5, 1.9, 1.6), (0.7, 0.7, 1.8), (1.8, 0.7, 1.7)], np.float32)[kind]
  d["agent_box"][:A] = box[:, None]
  d["agent_shape"][:A] = box
  d["agent_type"][:A] = kind
  d["agent_proto_type"][:A] = kind + 1
  d["agent_id"][:A] = 100 + np.arange(A)
  d["agent_mask"][:A] = True
  d["agent_valid"][:A] = True
  d["agent_role"][0, 0] = True
  d["agent_role"][1:f.eval_agents, 2] = True
  d["agent_eval"][: f.eval_agents] = True
  d["scenario_index"] = np.int32(index)
  d["num_steps"] = np.int32(NUM_STEPS)
  return Scene.from_dict({k: np.asarray(v, shapes[k][1]) for k, v in d.items()})


def noisy_futures(scene: Scene, rollouts: int, rng: np.random.Generator):
  """`wosac.Rollouts` [R, A, 80] of one numpy scene: its logged future plus a smooth random walk
  (what a trained policy's rollouts look like to the metrics: near the road, few collisions)."""
  from decompgail_jax.metrics.wosac import Rollouts
  fut = np.asarray(scene.agent_xyz)[:, CURRENT_INDEX + 1:]  # [A, 80, 3]
  A = fut.shape[0]
  walk = np.cumsum(rng.normal(0.0, 0.1, (rollouts, A, NUM_FUTURE, 2)), 2).astype(np.float32)
  head = np.broadcast_to(np.asarray(scene.agent_heading)[:, CURRENT_INDEX + 1:], (rollouts, A, NUM_FUTURE))
  return Rollouts(x=fut[None, ..., 0] + walk[..., 0], y=fut[None, ..., 1] + walk[..., 1],
                  z=np.broadcast_to(fut[None, ..., 2], (rollouts, A, NUM_FUTURE)).copy(),
                  heading=np.ascontiguousarray(head, np.float32))
