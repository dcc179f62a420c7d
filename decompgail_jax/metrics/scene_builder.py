"""A metric-only `Scene` from a parsed `Scenario` (the WOSAC view; model-only fields are zero).

Used by `metrics.scenes.scene_for_metrics` when `decompgail_jax.data.preprocess` is not available, and
for `metric_sizes` (the unpadded metric sizes of a scenario). Layout (decompgail_jax/data/scene.py): the A agents are the WOSAC
sim agents (tracks valid at the current step) in proto order; road edges and surface-street lanes
are flattened with polylines of < 2 points dropped; signals over the union of signalised lanes.
"""
from __future__ import annotations

import numpy as np

from decompgail_jax.data.scenario import LANE_SURFACE_STREET, Scenario
from decompgail_jax.data.scene import NUM_STEPS, Scene, scene_shapes
from decompgail_jax.errors import ScenarioError


def metric_sizes(sc: Scenario) -> dict[str, int]:
  """The unpadded sizes of a scenario's metric inputs: agents, edge points, lane points, signal lanes."""
  sim = sc.sim_agent_mask
  edges = sc.road_edges
  lanes = sc.lanes
  keep_l = (lanes.feature_type == LANE_SURFACE_STREET) & (lanes.count >= 2)
  return {"agents": int(sim.sum()), "edge_points": int(edges.count[edges.count >= 2].sum()),
          "lane_points": int(lanes.count[keep_l].sum()), "signal_lanes": int(sc.dynamic_map_states.lane_id.shape[0])}


def _flat(poly, keep):
  idx = np.flatnonzero(keep)
  if len(idx) == 0:
    return np.zeros((0, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int64)
  xyz = np.concatenate([poly.points(f) for f in idx]).astype(np.float32)
  pid = np.repeat(np.arange(len(idx), dtype=np.int32), poly.count[idx])
  fid = np.repeat(poly.feature_id[idx], poly.count[idx])
  return xyz, pid, fid


def metric_scene(sc: Scenario, max_agents: int | None = None, max_edge_points: int | None = None,
                 max_lane_points: int | None = None, max_signal_lanes: int | None = None,
                 max_map_tokens: int = 1) -> Scene:
  """Builds a numpy `Scene` holding the metric fields of `sc`, padded to the given sizes (default: tight)."""
  if sc.num_steps != NUM_STEPS:
    raise ScenarioError(f"scenario {sc.scenario_id}: has {sc.num_steps} steps, the metrics need {NUM_STEPS}")
  size = metric_sizes(sc)
  A = max_agents or max(size["agents"], 1)
  E = max_edge_points or max(size["edge_points"], 2)
  N = max_lane_points or max(size["lane_points"], 2)
  L = max_signal_lanes or max(size["signal_lanes"], 1)
  for what, have, cap in (("agents", size["agents"], A), ("edge_points", size["edge_points"], E),
                          ("lane_points", size["lane_points"], N), ("signal_lanes", size["signal_lanes"], L)):
    if have > cap:
      raise ScenarioError(f"scenario {sc.scenario_id}: {have} {what} exceed the padding {cap}")
  d = {k: np.zeros(s, dt) for k, (s, dt) in scene_shapes(A, max_map_tokens, E, N, L).items()}
  tr = sc.tracks
  sim = np.flatnonzero(sc.sim_agent_mask)
  n = len(sim)
  d["agent_mask"][:n] = True
  d["agent_valid"][:n] = tr.valid[sim]
  d["agent_xyz"][:n] = np.stack([tr.x[sim], tr.y[sim], tr.z[sim]], -1).astype(np.float32)
  d["agent_heading"][:n] = tr.heading[sim].astype(np.float32)
  d["agent_vel"][:n] = np.stack([tr.vx[sim], tr.vy[sim]], -1).astype(np.float32)
  d["agent_box"][:n] = np.stack([tr.length[sim], tr.width[sim], tr.height[sim]], -1).astype(np.float32)
  d["agent_proto_type"][:n] = tr.object_type[sim]
  d["agent_type"][:n] = np.clip(tr.object_type[sim] - 1, 0, 2) * np.isin(tr.object_type[sim], (1, 2, 3))
  d["agent_id"][:] = -1
  d["agent_id"][:n] = tr.object_id[sim]
  d["agent_role"][:n] = np.stack([tr.is_sdc[sim], tr.is_object_of_interest[sim], tr.is_track_to_predict[sim]], -1)
  d["agent_eval"][:n] = sc.evaluated_mask[sim]
  if np.any(sc.evaluated_mask & ~sc.sim_agent_mask):
    raise ScenarioError(f"scenario {sc.scenario_id}: an evaluated track is not valid at the current step")
  exyz, epid, _ = _flat(sc.road_edges, sc.road_edges.count >= 2)
  d["edge_poly"][:] = -1
  d["edge_xyz"][:len(exyz)] = exyz
  d["edge_poly"][:len(exyz)] = epid
  keep = (sc.lanes.feature_type == LANE_SURFACE_STREET) & (sc.lanes.count >= 2)
  lxyz, lpid, lfid = _flat(sc.lanes, keep)
  d["lane_poly"][:] = -1
  d["lane_id"][:] = -1
  d["lane_xyz"][:len(lxyz)] = lxyz
  d["lane_poly"][:len(lxyz)] = lpid
  d["lane_id"][:len(lxyz)] = lfid
  dms = sc.dynamic_map_states
  d["signal_lane_id"][:] = -1
  nl = dms.lane_id.shape[0]
  if dms.num_steps and nl:
    if dms.num_steps != NUM_STEPS:
      raise ScenarioError(f"scenario {sc.scenario_id}: dynamic_map_states has {dms.num_steps} steps, not {NUM_STEPS}")
    d["signal_lane_id"][:nl] = dms.lane_id
    d["signal_state"][:, :nl] = dms.state
    d["signal_present"][:, :nl] = dms.present
    d["signal_stop"][:, :nl] = dms.stop_point[..., :2].astype(np.float32)
  d["num_steps"] = np.int32(NUM_STEPS)
  return Scene.from_dict(d)
