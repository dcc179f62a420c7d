"""The model- and metric-ready scene: the fixed-shape record the cache stores and the loader batches.

One scene (leading batch dims `...` are added by the loader): A = `max_agents` agents (the WOSAC sim
agents, i.e. every track valid at the current step, in proto order, padded), T = 91 steps (the
testing split has only 11 real steps; later steps are invalid), M = `max_map_tokens` 3-point map
pieces (smart_catk.md 2.4), E = `max_edge_points` road-edge points, N = `max_lane_points`
surface-street lane points, L = `max_signal_lanes` signalised lanes.

All coordinates are in the global WOMD frame, cast to float32 (as the official metrics do);
the model only ever sees relative quantities, so nothing depends on the origin.
"""
from __future__ import annotations

import dataclasses

import flax.struct
import jax.numpy as jnp
import numpy as np

NUM_STEPS = 91
CURRENT_INDEX = 10
NUM_FUTURE = 80
# Agent types the model knows (proto type - 1); OTHER / UNSET sim agents are mapped to vehicle
# for the model's vocabulary and counted (the metrics still see their real proto type).
AGENT_VEHICLE, AGENT_PEDESTRIAN, AGENT_CYCLIST = 0, 1, 2


@flax.struct.dataclass
class Scene:
  """A preprocessed scene (numpy or jax arrays).

  Agents [..., A] / [..., A, T]:
    agent_mask: bool [A]         real (sim) agent, not padding.
    agent_valid: bool [A, T]     logged validity.
    agent_xyz: f32 [A, T, 3]     logged centre.
    agent_heading: f32 [A, T]    logged heading (as in the proto, wrapped).
    agent_vel: f32 [A, T, 2]     logged velocity.
    agent_box: f32 [A, T, 3]     logged (length, width, height) per step.
    agent_shape: f32 [A, 3]      mean (length, width, height) over valid steps.
    agent_type: i32 [A]          model type: 0 vehicle, 1 pedestrian, 2 cyclist.
    agent_proto_type: i32 [A]    proto Track.ObjectType (1 vehicle, ...), for the metrics.
    agent_id: i32 [A]            WOMD object id (-1 for padding).
    agent_role: bool [A, 3]      (is SDC, is object of interest, is track to predict).
    agent_eval: bool [A]         evaluated by WOSAC (SDC or track to predict).
  Map tokens [..., M]:
    map_mask: bool [M]; map_pos: f32 [M, 3, 2] (the piece's 3 points); map_theta: f32 [M]
    (heading of the first segment); map_type: i32 [M] point type 0-9; map_pl_type: i32 [M]
    polygon type 0 lane / 1 road edge / 2 road line / 3 crosswalk; map_light: i32 [M] light at
    the current step 0 none / 1 unknown / 2 stop / 3 go / 4 caution.
  Metric inputs (WOSAC map features, wosac.md 3.6 / 3.8):
    edge_xyz: f32 [E, 3], edge_poly: i32 [E] (road-edge polyline index per point, -1 padding,
    points of one polyline contiguous, in proto order).
    lane_xyz: f32 [N, 3], lane_poly: i32 [N] (surface-street lanes, same layout), lane_id: i32 [N]
    (feature id of each point's lane, -1 padding).
    signal_lane_id: i32 [L] (-1 padding), signal_state: i32 [T, L], signal_present: bool [T, L],
    signal_stop: f32 [T, L, 2].
  Scene:
    scenario_index: i32 []  index of the scenario in the split's id table (ids are strings,
    kept beside the cache in the manifest / the loader's id list).
    num_steps: i32 []       real steps in the log (91, or 11 for the testing split).
  """
  agent_mask: jnp.ndarray
  agent_valid: jnp.ndarray
  agent_xyz: jnp.ndarray
  agent_heading: jnp.ndarray
  agent_vel: jnp.ndarray
  agent_box: jnp.ndarray
  agent_shape: jnp.ndarray
  agent_type: jnp.ndarray
  agent_proto_type: jnp.ndarray
  agent_id: jnp.ndarray
  agent_role: jnp.ndarray
  agent_eval: jnp.ndarray
  map_mask: jnp.ndarray
  map_pos: jnp.ndarray
  map_theta: jnp.ndarray
  map_type: jnp.ndarray
  map_pl_type: jnp.ndarray
  map_light: jnp.ndarray
  edge_xyz: jnp.ndarray
  edge_poly: jnp.ndarray
  lane_xyz: jnp.ndarray
  lane_poly: jnp.ndarray
  lane_id: jnp.ndarray
  signal_lane_id: jnp.ndarray
  signal_state: jnp.ndarray
  signal_present: jnp.ndarray
  signal_stop: jnp.ndarray
  scenario_index: jnp.ndarray
  num_steps: jnp.ndarray

  def to_dict(self) -> dict:
    return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

  @classmethod
  def from_dict(cls, d: dict) -> "Scene":
    return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls)})


def scene_shapes(max_agents: int, max_map_tokens: int, max_edge_points: int, max_lane_points: int,
                 max_signal_lanes: int, num_steps: int = NUM_STEPS) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
  """The (shape, dtype) of every field of one unbatched `Scene`."""
  A, T, M, E, N, L = max_agents, num_steps, max_map_tokens, max_edge_points, max_lane_points, max_signal_lanes
  f32, i32, b = np.float32, np.int32, np.bool_
  return {
      "agent_mask": ((A,), b), "agent_valid": ((A, T), b), "agent_xyz": ((A, T, 3), f32),
      "agent_heading": ((A, T), f32), "agent_vel": ((A, T, 2), f32), "agent_box": ((A, T, 3), f32),
      "agent_shape": ((A, 3), f32), "agent_type": ((A,), i32), "agent_proto_type": ((A,), i32),
      "agent_id": ((A,), i32), "agent_role": ((A, 3), b), "agent_eval": ((A,), b),
      "map_mask": ((M,), b), "map_pos": ((M, 3, 2), f32), "map_theta": ((M,), f32), "map_type": ((M,), i32),
      "map_pl_type": ((M,), i32), "map_light": ((M,), i32),
      "edge_xyz": ((E, 3), f32), "edge_poly": ((E,), i32),
      "lane_xyz": ((N, 3), f32), "lane_poly": ((N,), i32), "lane_id": ((N,), i32),
      "signal_lane_id": ((L,), i32), "signal_state": ((T, L), i32), "signal_present": ((T, L), b),
      "signal_stop": ((T, L, 2), f32),
      "scenario_index": ((), i32), "num_steps": ((), i32),
  }


def abstract_scene(data_cfg, batch: int | None = None, sharding=None) -> "Scene":
  """A `Scene` of `jax.ShapeDtypeStruct`s at a data config's sizes (max_agents, max_map_tokens,
  max_edge_points, max_lane_points, max_signal_lanes, num_steps): unbatched, or [batch, ...] with
  `sharding` (None: host arrays, as `stack_scenes` gives). For tracing and compiling ahead."""
  import jax
  d = data_cfg
  shapes = scene_shapes(d.max_agents, d.max_map_tokens, d.max_edge_points, d.max_lane_points, d.max_signal_lanes,
                        d.num_steps)
  lead = () if batch is None else (int(batch),)
  return Scene.from_dict({k: jax.ShapeDtypeStruct(lead + s, dt, sharding=sharding) for k, (s, dt) in shapes.items()})


def dummy_scene(rng: np.random.Generator, max_agents: int = 8, max_map_tokens: int = 32, max_edge_points: int = 16,
                max_lane_points: int = 16, max_signal_lanes: int = 2, num_real_agents: int | None = None) -> Scene:
  """A random but well-formed scene for unit tests of models (straight-ish motion, valid masks)."""
  A, M = max_agents, max_map_tokens
  shapes = scene_shapes(A, M, max_edge_points, max_lane_points, max_signal_lanes)
  d = {k: np.zeros(s, dt) for k, (s, dt) in shapes.items()}
  n = A if num_real_agents is None else num_real_agents
  t = np.arange(NUM_STEPS) * 0.1
  head0 = rng.uniform(-np.pi, np.pi, n)
  speed = rng.uniform(0, 12, n)
  start = rng.uniform(-30, 30, (n, 2))
  d["agent_mask"][:n] = True
  d["agent_valid"][:n] = True
  d["agent_xyz"][:n, :, 0] = start[:, :1] + np.cos(head0)[:, None] * speed[:, None] * t
  d["agent_xyz"][:n, :, 1] = start[:, 1:] + np.sin(head0)[:, None] * speed[:, None] * t
  d["agent_heading"][:n] = head0[:, None]
  d["agent_vel"][:n, :, 0] = (np.cos(head0) * speed)[:, None]
  d["agent_vel"][:n, :, 1] = (np.sin(head0) * speed)[:, None]
  d["agent_box"][:n] = (4.5, 1.9, 1.6)
  d["agent_shape"][:n] = (4.5, 1.9, 1.6)
  d["agent_proto_type"][:n] = 1
  d["agent_id"][:] = -1
  d["agent_id"][:n] = np.arange(n) + 100
  d["agent_role"][0, 0] = True
  d["agent_eval"][: min(n, 3)] = True
  d["map_mask"][:] = True
  base = rng.uniform(-40, 40, (M, 2))
  th = rng.uniform(-np.pi, np.pi, M)
  for k in range(3):
    d["map_pos"][:, k] = base + 2.5 * k * np.stack([np.cos(th), np.sin(th)], -1)
  d["map_theta"][:] = th
  d["map_type"][:] = rng.integers(0, 10, M)
  d["map_pl_type"][:] = rng.integers(0, 4, M)
  d["map_light"][:] = rng.integers(0, 5, M)
  d["edge_poly"][:] = -1
  d["lane_poly"][:] = -1
  d["lane_id"][:] = -1
  d["signal_lane_id"][:] = -1
  d["num_steps"] = np.int32(NUM_STEPS)
  return Scene.from_dict({k: np.asarray(v) for k, v in d.items()})
