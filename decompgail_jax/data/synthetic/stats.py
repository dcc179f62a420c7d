"""Dataset statistics that matter for realism, from parsed WOMD scenarios (synthetic or real).

Per object type: speed, acceleration and yaw-rate percentiles (finite differences of the logged
positions / headings between valid consecutive steps, as the WOSAC features are computed); gap to the
leader for vehicles; collision rate (oriented-box overlap between valid agents); off-road rate
(a vehicle box corner on the right of its nearest road-edge segment, the WOSAC sign convention);
red-light running (a vehicle centre crossing a stop point while its lane is STOP / ARROW_STOP);
agents per scenario; map-feature counts.
"""
from __future__ import annotations

import glob
import json
import os
import sys

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from decompgail_jax.data import neighbours as nbr
from decompgail_jax.data.preprocess import build_scene
from decompgail_jax.data.scenario import TYPE_NAMES, Scenario, read_scenarios
from decompgail_jax.errors import ScenarioError, UserError

DT = 0.1
PCTS = (1, 5, 25, 50, 75, 95, 99)


def _wrap(a):
  return (a + np.pi) % (2 * np.pi) - np.pi


def kinematics(sc: Scenario):
  """Per-track samples: speed [A, T-1], acceleration [A, T-2], yaw rate [A, T-1] (NaN where undefined)."""
  tr = sc.tracks
  v = tr.valid
  v1 = v[:, 1:] & v[:, :-1]
  speed = np.where(v1, np.hypot(np.diff(tr.x, axis=1), np.diff(tr.y, axis=1)) / DT, np.nan)
  acc = np.diff(speed, axis=1) / DT
  yaw = np.where(v1, _wrap(np.diff(tr.heading, axis=1)) / DT, np.nan)
  return speed, acc, yaw


def box_corners(x, y, h, l, w):
  """f64 [..., 4, 2] corners of oriented boxes."""
  c, s = np.cos(h)[..., None], np.sin(h)[..., None]
  dx = np.array([1, 1, -1, -1]) * (l[..., None] / 2)
  dy = np.array([1, -1, -1, 1]) * (w[..., None] / 2)
  return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], -1)


def _sat_overlap(ca, cb):
  """bool [K]: do the boxes with corners ca, cb [K, 4, 2] overlap (separating-axis test)?"""
  out = np.ones(len(ca), bool)
  for poly in (ca, cb):
    for e in range(2):
      ax = poly[:, e + 1] - poly[:, e]
      ax = np.stack([-ax[:, 1], ax[:, 0]], -1)
      pa = np.einsum("kij,kj->ki", ca, ax)
      pb = np.einsum("kij,kj->ki", cb, ax)
      out &= ~((pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1)))
  return out


def collisions(sc: Scenario, shrink: float = 0.0):
  """(colliding bool [A], pair list [(a, b, t)]) for oriented boxes of valid agents (boxes shrunk by `shrink` m)."""
  tr = sc.tracks
  A, T = tr.valid.shape
  L, W = np.maximum(tr.length - shrink, 0.05), np.maximum(tr.width - shrink, 0.05)
  diag = np.hypot(L, W) / 2
  coll = np.zeros(A, bool)
  pairs = []
  if A < 2:
    return coll, pairs
  iu, ju = np.triu_indices(A, 1)
  d = np.hypot(tr.x[iu] - tr.x[ju], tr.y[iu] - tr.y[ju])  # [Pairs, T]
  cand = (d < diag[iu] + diag[ju]) & tr.valid[iu] & tr.valid[ju]
  p, t = np.nonzero(cand)
  if len(p) == 0:
    return coll, pairs
  a, b = iu[p], ju[p]
  corners = box_corners(tr.x, tr.y, tr.heading, L, W)
  hit = _sat_overlap(corners[a, t], corners[b, t])
  coll[a[hit]] = True
  coll[b[hit]] = True
  return coll, list(zip(a[hit].tolist(), b[hit].tolist(), t[hit].tolist()))


def offroad_points(edges, q: np.ndarray) -> np.ndarray:
  """bool [n]: points q [n, 2] on the off-road (right) side of their nearest road-edge segment.

  `edges` is the `Polylines` of road edges. At a vertex shared by the two nearest segments the WOSAC
  rule applies: a convex vertex is on-road only if both segments say so, a reflex one if either does.
  """

  if edges.num_points < 2 or len(q) == 0:
    return np.zeros(len(q), bool)
  pts = edges.xyz[:, :2]
  feat = edges.point_feature
  _, k = cKDTree(pts).query(q)
  n = len(pts)
  res = []
  for lo in (-1, 0):
    s_i = np.clip(k + lo, 0, n - 2)
    e_i = s_i + 1
    ok = (feat[s_i] == feat[e_i]) & (feat[s_i] == feat[k])
    s, en = pts[s_i], pts[e_i]
    seg = en - s
    l2 = np.maximum((seg ** 2).sum(1), 1e-12)
    tt = np.clip(((q - s) * seg).sum(1) / l2, 0.0, 1.0)
    dist = np.where(ok, np.hypot(*(q - s - tt[:, None] * seg).T), np.inf)
    side = seg[:, 0] * (q[:, 1] - s[:, 1]) - seg[:, 1] * (q[:, 0] - s[:, 0])  # > 0: left (on-road)
    res.append((dist, side, seg))
  (d0, s0, g0), (d1, s1, g1) = res
  on0, on1 = s0 > 0, s1 > 0
  convex = g0[:, 0] * g1[:, 1] - g0[:, 1] * g1[:, 0] > 0
  tie = np.abs(d0 - d1) < 1e-9
  on = np.where(tie, np.where(convex, on0 & on1, on0 | on1), np.where(d0 < d1, on0, on1))
  return ~on & (np.minimum(d0, d1) > 1e-6)


def offroad(sc: Scenario, idx: np.ndarray) -> np.ndarray:
  """bool [len(idx), T]: any box corner of the tracks idx on the off-road side of the nearest road edge."""
  tr = sc.tracks
  T = tr.valid.shape[1]
  if len(idx) == 0:
    return np.zeros((0, T), bool)
  corners = box_corners(tr.x[idx], tr.y[idx], tr.heading[idx], tr.length[idx], tr.width[idx])  # [n, T, 4, 2]
  off = offroad_points(sc.road_edges, corners.reshape(-1, 2))
  return off.reshape(len(idx), T, 4).any(2) & tr.valid[idx]


def red_light_violations(sc: Scenario) -> list[tuple[int, int, int]]:
  """(track, step, signal lane id) where a vehicle centre crosses a red stop point along its lane."""
  dms = sc.dynamic_map_states
  tr = sc.tracks
  if dms.num_steps < 2 or dms.lane_id.size == 0:
    return []
  lane_idx = {int(f): i for i, f in enumerate(sc.lanes.feature_id)}
  veh = np.nonzero(tr.object_type == 1)[0]
  out = []
  T = min(dms.num_steps, tr.valid.shape[1])
  for k, lid in enumerate(dms.lane_id):
    li = lane_idx.get(int(lid))
    if li is None or sc.lanes.count[li] < 2:
      continue
    p = sc.lanes.points(li)[:, :2]
    u = p[1] - p[0]
    u = u / max(np.hypot(*u), 1e-9)
    for t in range(1, T):
      if dms.state[t, k] not in (1, 4) or not dms.present[t, k]:
        continue
      sp = dms.stop_point[t, k, :2]
      ok = tr.valid[veh, t] & tr.valid[veh, t - 1]
      rel0 = np.stack([tr.x[veh, t - 1] - sp[0], tr.y[veh, t - 1] - sp[1]], -1)
      rel1 = np.stack([tr.x[veh, t] - sp[0], tr.y[veh, t] - sp[1]], -1)
      a0, a1 = rel0 @ u, rel1 @ u
      lat = np.abs(rel1[:, 0] * u[1] - rel1[:, 1] * u[0])
      align = np.cos(tr.heading[veh, t]) * u[0] + np.sin(tr.heading[veh, t]) * u[1]
      hit = ok & (a0 < 0) & (a1 >= 0) & (lat < 2.0) & (align > 0.7)
      out += [(int(a), t, int(lid)) for a in veh[hit]]
  return out


def leader_gaps(sc: Scenario) -> np.ndarray:
  """Bumper gaps (m) from each valid vehicle to the nearest vehicle ahead in its lane (within 60 m)."""
  tr = sc.tracks
  veh = np.nonzero(tr.object_type == 1)[0]
  gaps = []
  for t in range(0, tr.valid.shape[1], 5):
    a = veh[tr.valid[veh, t]]
    if len(a) < 2:
      continue
    x, y, h, l = tr.x[a, t], tr.y[a, t], tr.heading[a, t], tr.length[a, t]
    rx, ry = x[None, :] - x[:, None], y[None, :] - y[:, None]
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    dx, dy = rx * c + ry * s, -rx * s + ry * c
    same = (dx > 0) & (np.abs(dy) < 1.75) & (np.cos(h[None, :] - h[:, None]) > 0.7)
    g = np.where(same, dx - (l[:, None] + l[None, :]) / 2, np.inf).min(1)
    gaps += g[np.isfinite(g) & (g < 60)].tolist()
  return np.asarray(gaps)


def _pct(x) -> dict:
  x = np.asarray(x, np.float64)
  x = x[np.isfinite(x)]
  if x.size == 0:
    return {"n": 0}
  d = {f"p{p}": round(float(np.percentile(x, p)), 3) for p in PCTS}
  d.update(n=int(x.size), mean=round(float(x.mean()), 3), max_abs=round(float(np.abs(x).max()), 3))
  return d


def dataset_stats(scenarios) -> dict:
  """The summary dictionary for an iterable of `Scenario`s."""
  kin = {t: {"speed": [], "accel": [], "yaw_rate": []} for t in (1, 2, 3, 4)}
  tracks_per_type = {t: [] for t in (1, 2, 3, 4)}
  n_agents, n_current, gaps = [], [], []
  coll_agents = {t: [0, 0] for t in (1, 2, 3, 4)}
  veh_coll_steps = [0, 0]
  off_steps, off_agents = [0, 0], [0, 0]
  red, red_den = 0, 0
  map_counts: dict[str, list[int]] = {}
  signals, changes, n = 0, 0, 0
  for sc in scenarios:
    n += 1
    tr = sc.tracks
    speed, acc, yaw = kinematics(sc)
    for t in kin:
      m = tr.object_type == t
      kin[t]["speed"].append(speed[m].ravel())
      kin[t]["accel"].append(acc[m].ravel())
      kin[t]["yaw_rate"].append(yaw[m].ravel())
      tracks_per_type[t].append(int(m.sum()))
    n_agents.append(tr.num_tracks)
    n_current.append(int(sc.sim_agent_mask.sum()))
    gaps.append(leader_gaps(sc))
    coll, pairs = collisions(sc)
    for t in coll_agents:
      m = tr.object_type == t
      coll_agents[t][0] += int(coll[m].sum())
      coll_agents[t][1] += int(m.sum())
    veh = tr.object_type == 1
    vv = {(a, b, t) for a, b, t in pairs if veh[a] and veh[b]}
    veh_coll_steps[0] += len({(a, t) for a, b, t in vv} | {(b, t) for a, b, t in vv})
    veh_coll_steps[1] += int(tr.valid[veh].sum())
    vi = np.nonzero(veh)[0]
    off = offroad(sc, vi)
    off_steps[0] += int(off.sum())
    off_steps[1] += int(tr.valid[vi].sum())
    off_agents[0] += int(off.any(1).sum())
    off_agents[1] += len(vi)
    viol = red_light_violations(sc)
    red += len({(a, t) for a, t, _ in viol})
    red_den += int(tr.valid[vi].sum())
    for k, c in sc.map_feature_counts().items():
      map_counts.setdefault(k, []).append(c)
    dms = sc.dynamic_map_states
    if dms.lane_id.size:
      signals += 1
      changes += int((np.diff(dms.state, axis=0) != 0).any())
  if n == 0:
    raise UserError("dataset_stats: no scenarios found")
  out = {"num_scenarios": n, "per_type": {}}
  for t, d in kin.items():
    name = TYPE_NAMES[t]
    out["per_type"][name] = {"tracks": int(sum(tracks_per_type[t])),
                             "tracks_per_scenario": round(float(np.mean(tracks_per_type[t])), 2)}
    for k, v in d.items():
      out["per_type"][name][k] = _pct(np.concatenate(v) if v else [])
  out["gap_to_leader_m"] = _pct(np.concatenate(gaps) if gaps else [])
  out["collision_rate"] = {TYPE_NAMES[t]: round(c / max(d, 1), 5) for t, (c, d) in coll_agents.items()}
  out["collision_rate"]["vehicle_steps"] = round(veh_coll_steps[0] / max(veh_coll_steps[1], 1), 6)
  out["offroad_rate"] = {"vehicle_steps": round(off_steps[0] / max(off_steps[1], 1), 6),
                         "vehicles": round(off_agents[0] / max(off_agents[1], 1), 5)}
  out["red_light_running"] = {"violations": red, "per_vehicle_step": round(red / max(red_den, 1), 7)}
  out["agents_per_scenario"] = _pct(n_agents)
  out["valid_at_current_step"] = _pct(n_current)
  out["map_features_per_scenario"] = {k: round(float(np.mean(v)), 2) for k, v in map_counts.items()}
  out["signals"] = {"scenarios_with_signals": signals, "scenarios_with_phase_change": changes}
  return out


def resolve_paths(spec: str) -> list[str]:
  """A directory (all *.tfrecord* files in it), a glob, or a file."""
  if os.path.isdir(spec):
    paths = sorted(p for p in glob.glob(os.path.join(spec, "*")) if ".tfrecord" in os.path.basename(p)
                   and not os.path.basename(p).count(".tmp-"))
  elif any(ch in spec for ch in "*?["):
    paths = sorted(glob.glob(spec))
  elif os.path.isfile(spec):
    paths = [spec]
  else:
    raise FileNotFoundError(f"{spec}: no such file or directory")
  if not paths:
    raise UserError(f"{spec}: no TFRecord files found")
  return paths


def stats_for_paths(paths, progress: bool = True, data_cfg=None, neighbour_targets: int | None = None,
                    graphs: dict | None = None) -> dict:
  """`dataset_stats` of every scenario in `paths`; with a data config also "neighbours" (`neighbour_stats`
  of the scenes `preprocess.build_scene` makes at that config), in the same pass over the files."""

  scenes = []

  def gen():
    for p in tqdm(paths, desc="dataset stats", unit="file", file=sys.stderr, disable=not progress):
      for _, sc in read_scenarios(p):
        if data_cfg is not None:
          scenes.append(_scene_histograms(sc, data_cfg, graphs, neighbour_targets))
        yield sc

  st = dataset_stats(gen())
  if data_cfg is not None:
    st["neighbours"] = neighbour_stats(scenes, graphs, neighbour_targets)
  return st


def _scene_histograms(sc: Scenario, data_cfg, graphs: dict, max_targets: int | None):
  """The scene's neighbour histograms at every preset's radii, or None when it does not fit the config."""
  try:
    scene, _ = build_scene(sc, data_cfg)
  except ScenarioError:
    return None
  return nbr.scene_histograms(scene, graphs, max_targets)


def neighbour_stats(per_scene: list, graphs: dict, max_targets: int | None = None) -> dict:
  """scenes / skipped (did not fit the data config), targets_per_scene, and per preset and graph the
  histogram summary at the preset's cap (neighbours.preset_table) from per-scene histograms."""
  hists = {}
  for h in per_scene:
    if h is not None:
      hists = nbr.add_histograms(hists, h)
  return {"scenes": sum(h is not None for h in per_scene), "skipped": sum(h is None for h in per_scene),
          "targets_per_scene": max_targets, "table": nbr.preset_table(hists, graphs), "histograms": hists}


def format_summary(st: dict) -> str:
  lines = [f"scenarios: {st['num_scenarios']}"]
  for name, d in st["per_type"].items():
    if d["tracks"] == 0:
      continue
    sp, ac, yr = d["speed"], d["accel"], d["yaw_rate"]
    lines.append(f"{name:10s} tracks/scn {d['tracks_per_scenario']:6.2f}  speed p50/p95/max {sp.get('p50', 0):.2f}/"
                 f"{sp.get('p95', 0):.2f}/{sp.get('max_abs', 0):.2f} m/s  |accel| p99 {max(abs(ac.get('p1', 0)), abs(ac.get('p99', 0))):.2f}"
                 f" max {ac.get('max_abs', 0):.2f} m/s2  |yaw| p99 {max(abs(yr.get('p1', 0)), abs(yr.get('p99', 0))):.3f} max "
                 f"{yr.get('max_abs', 0):.3f} rad/s")
  g = st["gap_to_leader_m"]
  if g.get("n"):
    lines.append(f"gap to leader p5/p50/p95: {g['p5']:.2f}/{g['p50']:.2f}/{g['p95']:.2f} m")
  lines.append(f"collision rate (agents ever overlapping): {json.dumps(st['collision_rate'])}")
  lines.append(f"off-road rate: {json.dumps(st['offroad_rate'])}")
  lines.append(f"red-light running: {json.dumps(st['red_light_running'])}")
  a = st["agents_per_scenario"]
  lines.append(f"agents per scenario p1/p50/max: {a['p1']:.0f}/{a['p50']:.0f}/{a['max_abs']:.0f} (mean {a['mean']:.1f})")
  lines.append(f"map features per scenario: {json.dumps(st['map_features_per_scenario'])}")
  lines.append(f"signals: {json.dumps(st['signals'])}")
  if "neighbours" in st:
    nb = st["neighbours"]
    k = nb["targets_per_scene"]
    lines.append(nbr.format_table(nb["table"], f"neighbours within radius per target, {nb['scenes']} scenes "
                                  f"({nb['skipped']} did not fit the data config; "
                                  f"{'all targets' if k is None else f'<= {k} targets per graph and scene'})"))
  return "\n".join(lines)
