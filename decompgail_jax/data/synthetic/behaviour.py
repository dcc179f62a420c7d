"""Agent behaviour of the synthetic world: vectorised numpy over agents, stepped at 10 Hz.

Drivers (vehicles and cyclists) live in Frenet coordinates on their route through the lane graph:
lane (= route[:, 0]), arc length s, lateral offset d and heading relative to the lane psi. The route
is re-anchored on every lane change so route[:, 0] is always the current lane and cum[:, k] is the
arc length from the current lane's start to the start of route lane k.

Longitudinal: IDM with per-driver parameters against the nearest of: the leader on the route (lanes
sorted by (lane, s); lane-changers also occupy their previous lane), a diverging junction neighbour,
a red / amber-stop line, an unreleased stop sign, a conflicting vehicle that has the right of way
(junction conflict zones with gap acceptance), a pedestrian in the path. Curve speeds are
anticipated. Lateral: a pure-pursuit law on the Frenet offset with rate-limited relative heading
(kinematic: no turning in place), so lane changes (MOBIL) are smooth. Small OU noise on
acceleration and on the lateral target gives human jitter. Pedestrians walk along sidewalk paths or
cross at crosswalks on walk phases, yielding to anything just ahead of them.

Stepping: the world advances in blocks of DECIDE_EVERY steps. Decisions are taken at the start of a
block; within it only the lateral recurrence runs step by step, and all poses of the block are
looked up at once. Initial drivers placed too close are dropped, and a final pass ends any track
whose box would overlap another's (rare; counted in `trace["truncated"]`), so logs are overlap-free.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from decompgail_jax.data.synthetic import geometry as geo
from decompgail_jax.data.synthetic import roads
from decompgail_jax.data.synthetic import signals as sig

DT = 0.1
ROUTE = 6  # lanes kept ahead in a route
DECIDE_EVERY = 5  # perception / decision period in steps (0.5 s, a human reaction time)
MOBIL_EVERY = 10  # lane-change decisions and new entries, after the last step of every other block
KIND_DRIVER, KIND_PARKED, KIND_PED, KIND_STATIC = 0, 1, 2, 3
TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = 1, 2, 3, 4
MAX_TRACKS = 128
_INF = 1e9


@dataclasses.dataclass(frozen=True)
class Trajectories:
  """Logged agent states in the local frame (A agents, T recorded steps).

  Attributes:
    x, y, heading, vx, vy: f64 [A, T] (zeros where invalid); valid: bool [A, T].
    length, width, height: f64 [A]; object_type: i32 [A] (proto Track.ObjectType); kind: i32 [A] (KIND_*).
  """
  x: np.ndarray
  y: np.ndarray
  heading: np.ndarray
  vx: np.ndarray
  vy: np.ndarray
  valid: np.ndarray
  length: np.ndarray
  width: np.ndarray
  height: np.ndarray
  object_type: np.ndarray
  kind: np.ndarray


class _Paths:
  """Uniformly sampled polylines stored flat (like LaneTable) for interpolated poses."""

  def __init__(self, polylines):
    self.count = np.array([len(p) for p in polylines], np.int64)
    self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(np.int64)
    self.pts = np.concatenate(polylines) if polylines else np.zeros((0, 2))
    self.hdg = np.concatenate([geo.headings(p) for p in polylines]) if polylines else np.zeros(0)
    self.length = np.array([geo.arc_length(p)[-1] for p in polylines])
    self.ds = self.length / np.maximum(self.count - 1, 1)


def _pose(tab, idx, s):
  """(x, y, heading) at arc length s on polylines idx of a LaneTable / _Paths (s clamped)."""
  u = np.minimum(np.maximum(s / tab.ds[idx], 0.0), tab.count[idx] - 1.000001)
  i = u.astype(np.int64)
  f = u - i
  k = tab.start[idx] + i
  p0, p1 = tab.pts[k], tab.pts[k + 1]
  x = p0[:, 0] + f * (p1[:, 0] - p0[:, 0])
  y = p0[:, 1] + f * (p1[:, 1] - p0[:, 1])
  h = tab.hdg[k] + f * (tab.hdg[k + 1] - tab.hdg[k])
  return x, y, h


def _vehicle_dims(rng, n):
  r = rng.random(n)
  L = np.where(r < 0.76, rng.uniform(4.2, 5.1, n), np.where(r < 0.96, rng.uniform(4.8, 5.8, n), rng.uniform(7.0, 11.0, n)))
  W = np.where(r < 0.76, rng.uniform(1.8, 2.0, n), np.where(r < 0.96, rng.uniform(1.95, 2.15, n), rng.uniform(2.4, 2.6, n)))
  H = np.where(r < 0.76, rng.uniform(1.4, 1.7, n), np.where(r < 0.96, rng.uniform(1.7, 2.1, n), rng.uniform(2.9, 3.5, n)))
  return L, W, H


class _Drivers:
  """Mutable driver state (N drivers, including a pool that enters later)."""

  def __init__(self, lanes: roads.LaneTable, rng, lane, s, typ, n_pool):
    n0 = len(lane)
    N = n0 + n_pool
    self.N, self.lanes, self.rng = N, lanes, rng
    self._opt_cache = {}
    self.typ = np.concatenate([typ, np.full(n_pool, TYPE_VEHICLE)]).astype(np.int32)
    cyc = self.typ == TYPE_CYCLIST
    L, W, H = _vehicle_dims(rng, N)
    self.length = np.where(cyc, rng.uniform(1.7, 1.9, N), L)
    self.width = np.where(cyc, rng.uniform(0.6, 0.8, N), W)
    self.height = np.where(cyc, rng.uniform(1.6, 1.8, N), H)
    big = self.length > 6.5
    # IDM and decision parameters drawn per driver.
    self.v0f = np.clip(rng.normal(1.02, 0.08, N), 0.85, 1.18)
    self.v_bike = rng.uniform(3.5, 6.5, N)
    self.T = rng.uniform(1.0, 1.8, N)
    self.s0 = rng.uniform(1.8, 3.0, N)
    self.amax = np.where(big, rng.uniform(0.7, 1.0, N), rng.uniform(1.0, 1.9, N))
    self.b = rng.uniform(1.5, 2.5, N)
    self.alat = rng.uniform(0.85, 1.15, N)
    self.tgap = rng.uniform(3.5, 5.5, N)
    self.bdil = rng.uniform(2.5, 4.0, N)
    self.stop_need = rng.integers(6, 16, N)
    self.lc_thr = rng.uniform(0.2, 0.6, N)
    self.noise_s = rng.uniform(0.05, 0.2, N)
    # Dynamic state.
    self.route = -np.ones((N, ROUTE), np.int64)
    self.cum = np.full((N, ROUTE), _INF)
    self.cap = np.full((N, ROUTE), _INF)  # desired-speed cap on each route lane (limits, curves; m/s)
    self.s = np.zeros(N)
    self.s[:n0] = s
    self.d = rng.normal(0.0, 0.12, N)
    self.psi = np.zeros(N)
    self.v = np.zeros(N)
    self.a = np.zeros(N)
    self.active = np.zeros(N, bool)
    self.active[:n0] = True
    self.born = self.active.copy()
    self.amber_dec = np.zeros(N, bool)
    self.amber_go = np.zeros(N, bool)
    self.c_prev = -np.ones(N, np.int64)
    self.released = np.zeros(N, bool)
    self.stop_cnt = np.zeros(N, np.int64)
    self.commit_t = np.zeros(N)
    self.chg = np.zeros(N, bool)
    self.prev_lane = np.zeros(N, np.int64)
    self.cool = rng.integers(0, 40, N)
    self.noise = np.zeros(N)
    self.wander = self.d.copy()
    self.is_car = (self.typ == TYPE_VEHICLE).astype(np.float64)
    for i in range(n0):
      self.set_route(i, int(lane[i]))

  def _options(self, lane: int, cyclist: bool):
    """(exit lanes, cumulative route weights) of a lane as Python lists (cyclists avoid left turns)."""
    key = (lane, cyclist)
    opt = self._opt_cache.get(key)
    if opt is None:
      L = self.lanes
      ex = [int(e) for e in L.exits[lane] if e >= 0]
      w = [float(x) for e, x in zip(L.exits[lane], L.exit_w[lane]) if e >= 0]
      if cyclist:
        keep = [L.turn[e] != roads.TURN_LEFT for e in ex]
        if any(keep):
          ex = [e for e, k in zip(ex, keep) if k]
          w = [x for x, k in zip(w, keep) if k]
      opt = (ex, list(np.cumsum(w)) if w else [])
      self._opt_cache[key] = opt
    return opt

  def walk(self, lane: int, k: int, cyclist: bool) -> list[int]:
    """A random route of up to k lanes from `lane`, exits drawn by their weights."""
    out = [lane]
    while len(out) < k:
      ex, cum = self._options(out[-1], cyclist)
      if not ex:
        break
      u = self.rng.random() * cum[-1]
      out.append(next((e for e, c in zip(ex, cum) if c > u), ex[-1]))
    return out

  def set_route(self, i: int, lane: int):
    r = self.walk(lane, ROUTE, bool(self.typ[i] == TYPE_CYCLIST))
    self.route[i] = -1
    self.route[i, :len(r)] = r
    self.cum[i] = _INF
    self.cum[i, :len(r)] = np.concatenate([[0.0], np.cumsum(self.lanes.length[r[:-1]])])
    L = self.lanes
    cap = np.minimum(L.v_cap[r] * math.sqrt(self.alat[i]), L.speed_mph[r] * 0.44704 * self.v0f[i])
    if self.typ[i] == TYPE_CYCLIST:
      cap = np.minimum(cap, self.v_bike[i])
    self.cap[i] = _INF
    self.cap[i, :len(r)] = cap

  def advance(self, idx: np.ndarray):
    """Moves drivers idx to the next lane of their routes (routes reach a dead end within ROUTE lanes)."""
    old_len = self.lanes.length[self.route[idx, 0]]
    self.s[idx] -= old_len
    self.route[idx, :-1] = self.route[idx, 1:]
    self.route[idx, -1] = -1
    self.cum[idx, :-1] = self.cum[idx, 1:] - old_len[:, None]
    self.cum[idx, -1] = _INF
    self.cap[idx, :-1] = self.cap[idx, 1:]
    self.cap[idx, -1] = _INF
    self.chg[idx] = False


def _idm_term(v, gap, dv, s0, T, amax, b):
  s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(amax * b)))
  return (s_star / np.maximum(gap, 0.05)) ** 2


def _spawn_drivers(net: roads.Network, rng, mean_gap: float, budget: int):
  L = net.lanes
  lane, s, typ = [], [], []
  cyc_p = rng.choice([0.0, 0.03, 0.08], p=[0.5, 0.35, 0.15])
  for l in rng.permutation(L.num_lanes):
    if L.junction[l]:
      continue
    bike = bool(L.bike[l])
    if bike and rng.random() < 0.5:
      continue
    rightmost = L.right_nb[l] < 0 and L.lane_type[l] == roads.LANE_SURFACE
    pos = L.length[l] - rng.uniform(3.0, 20.0)
    gap = mean_gap * (4.0 if bike else 1.0)
    while pos > 3.0 and len(lane) < budget:
      lane.append(l)
      s.append(pos)
      cyc = bike or (rightmost and rng.random() < cyc_p)
      typ.append(TYPE_CYCLIST if cyc else TYPE_VEHICLE)
      pos -= 5.0 + 2.5 + rng.exponential(gap) + (6.0 if rng.random() < 0.04 else 0.0)
  return np.asarray(lane, np.int64), np.asarray(s), np.asarray(typ, np.int32)


class _Peds:
  """Pedestrian state on a path store: walkers, standers and crossers."""

  def __init__(self, net: roads.Network, rng, n_walk: int, n_stand: int, n_cross: int):
    polys, self.path_cw = [], []
    for sw in net.sidewalks:
      if len(sw) >= 4:
        polys += [sw, sw[::-1].copy()]
        self.path_cw += [-1, -1]
    n_side = len(polys)
    for pts, k in net.crossings:
      polys.append(pts)
      self.path_cw.append(k)
    self.paths = _Paths(polys)
    self.path_cw = np.asarray(self.path_cw, np.int64)
    path, s, v_des, wait, lat, xy = [], [], [], [], [], []

    def place(p, s_, lat_):
      x, y, h = _pose(self.paths, np.array([p]), np.array([s_]))
      q = (x[0] - math.sin(h[0]) * lat_, y[0] + math.cos(h[0]) * lat_)
      if any((q[0] - a) ** 2 + (q[1] - b) ** 2 < 1.4 ** 2 for a, b in xy):
        return False
      xy.append(q)
      return True

    if n_side:
      for k in range(n_walk + n_stand):
        walker = k < n_walk
        p = int(rng.integers(n_side))
        if not walker:
          p -= p % 2  # standers keep to the building side of the forward sidewalk
        s_ = rng.uniform(2.0, max(self.paths.length[p] - 2.0, 2.5))
        lat_ = -rng.uniform(0.55, 1.0) if walker else -rng.uniform(1.9, 2.3)
        if not place(p, s_, lat_):
          continue
        path.append(p)
        s.append(s_)
        v_des.append(rng.uniform(1.0, 1.7) if walker else 0.0)
        wait.append(False)
        lat.append(lat_)
    for _ in range(n_cross if len(polys) > n_side else 0):
      p = int(rng.integers(n_side, len(polys)))
      s_, lat_ = rng.uniform(0.0, 0.6), -rng.uniform(0.45, 1.0)  # keep right on the crosswalk
      if not place(p, s_, lat_):
        continue
      path.append(p)
      s.append(s_)
      v_des.append(rng.uniform(1.1, 1.7))
      wait.append(True)
      lat.append(lat_)
    self.P = len(path)
    self.path = np.asarray(path, np.int64)
    self.s = np.asarray(s, np.float64)
    self.v_des = np.asarray(v_des, np.float64)
    self.v = np.where(np.asarray(wait, bool), 0.0, self.v_des)
    self.wait = np.asarray(wait, bool)
    self.lat = np.asarray(lat, np.float64)
    self.crosser = self.path_cw[self.path] >= 0 if self.P else np.zeros(0, bool)
    self.active = np.ones(self.P, bool)
    self.length = rng.uniform(0.5, 0.9, self.P)
    self.width = rng.uniform(0.5, 0.8, self.P)
    self.height = rng.uniform(1.5, 1.9, self.P)
    self.heading = None
    self.stand_h = rng.uniform(-np.pi, np.pi, self.P)
    self.x = self.y = self.h = np.zeros(0)
    self.movers = np.nonzero(self.v_des > 0)[0]
    if self.P:
      self.pose()

  def pose(self, idx=None):
    """Updates the poses of pedestrians idx (all when None)."""
    if idx is None:
      x, y, h = _pose(self.paths, self.path, self.s)
      self.x, self.y, self.h = x - np.sin(h) * self.lat, y + np.cos(h) * self.lat, h
      return
    x, y, h = _pose(self.paths, self.path[idx], self.s[idx])
    self.x[idx], self.y[idx], self.h[idx] = x - np.sin(h) * self.lat[idx], y + np.cos(h) * self.lat[idx], h


def simulate(net: roads.Network, plan: sig.SignalPlan | None, rng: np.random.Generator, num_steps: int = 91,
             warmup: int = 16, trace: dict | None = None) -> Trajectories:
  """Runs the world for warmup + num_steps steps at 10 Hz and returns the last num_steps.

  `trace`, when given, receives per-step driver internals (lane, s, d, psi, v, gap_l, gap_o) for debugging.
  """
  T_sim = warmup + num_steps
  times = (np.arange(T_sim) - warmup) * DT
  if plan is not None and len(net.controlled):
    sig_states = sig.lane_states(plan, times)
  else:
    sig_states = np.zeros((T_sim, 1), np.int32)
  walk = sig.walk_allowed(plan, net.crosswalk_group, times) if len(net.crosswalks) else np.zeros((T_sim, 0), bool)
  pop = _populate(net, rng)
  rec, rec_valid = _run_blocks(net, pop.D, pop.P, sig_states, walk, pop.rate, rng, T_sim, warmup, trace)
  rec = {k: a[warmup:] for k, a in rec.items()}
  rec_valid = rec_valid[warmup:]
  return _assemble(pop, rec, rec_valid, num_steps, rng, trace)


@dataclasses.dataclass(frozen=True)
class _Population:
  """The agents of a scene before its first step: drivers D (with the entry pool), pedestrians P, parked
  vehicles parked f64 [K, 3] and static objects statics f64 [Q, 3] (x, y, heading), and the entry rate
  (entries per source per MOBIL period)."""
  D: _Drivers
  P: _Peds
  parked: np.ndarray
  statics: np.ndarray
  rate: float


def _populate(net: roads.Network, rng) -> _Population:
  """Populations (the budget keeps every scene within WOMD's 128 tracks), with overlapping spawns dropped."""
  L = net.lanes
  density = rng.choice(3, p=[0.3, 0.45, 0.25])
  mean_gap = [rng.uniform(35, 70), rng.uniform(14, 35), rng.uniform(5, 14)][density]
  parked = net.parking[:max(0, min(len(net.parking), int(rng.integers(8, 40))))]
  if len(parked) > 30:
    parked = parked[rng.permutation(len(parked))[:30]]
  statics = net.static_spots[:6]
  ped_scale = rng.choice([0.0, 0.5, 1.0, 2.0], p=[0.2, 0.35, 0.3, 0.15])
  n_walk = int(rng.poisson(4 * ped_scale)) if net.sidewalks else 0
  n_stand = int(rng.poisson(2 * ped_scale)) if net.sidewalks else 0
  n_cross = int(rng.poisson(3 * ped_scale)) if net.crossings else 0
  n_ped = min(n_walk + n_stand + n_cross, 30)
  n_pool = int(min(16, max(0, len(net.sources)) * 3))
  budget = max(4, MAX_TRACKS - len(parked) - len(statics) - n_ped - n_pool)
  lane0, s0, typ0 = _spawn_drivers(net, rng, mean_gap, min(budget, 90))
  D = _Drivers(L, rng, lane0, s0, typ0, n_pool)
  P = _Peds(net, rng, min(n_walk, 30), min(n_stand, 30 - min(n_walk, 30)), max(0, n_ped - n_walk - n_stand))
  rate = (rng.uniform(0.05, 0.35) * (3 - density) / 2 + 0.05) * MOBIL_EVERY / 10  # entries per source per second
  _update_pose(D, L)
  _drop_spawn_overlaps(D, len(lane0))
  if P.P:
    P.heading = np.where(P.v_des > 0, P.h, P.stand_h)
    P.blocked = np.zeros(P.P, bool)
  return _Population(D=D, P=P, parked=parked, statics=statics, rate=rate)


def _run_blocks(net: roads.Network, D: _Drivers, P: _Peds, sig_states, walk, rate: float, rng, T_sim: int,
                warmup: int, trace: dict | None):
  """All T_sim steps of drivers and pedestrians: ({x, y, h, v}: f64 [T_sim, N + P], valid: bool [T_sim, N + P]).

  Blocks of DECIDE_EVERY steps: decisions start a block, MOBIL / entries end every other one.
  """
  L = net.lanes
  N = D.N
  rec = {k: np.zeros((T_sim, N + P.P)) for k in ("x", "y", "h", "v")}
  rec_valid = np.zeros((T_sim, N + P.P), bool)
  for t0, t1 in _blocks(T_sim):
    K = t1 - t0
    decide = t0 % DECIDE_EVERY == 0
    if decide:
      _perceive(D, L, sig_states[t0], t0, P)
      _control(D, t0 == 0, rng)
    blk = _integrate_block(D, L, K)
    mob = t1 % MOBIL_EVERY == 0
    if decide and P.P:
      _peds_decide(P, blk.act[0], blk.x[0], blk.y[0], blk.h[0], blk.v[0], D.length, D.width, walk[t0], rng)
    if mob:
      _mobil_enter(D, L, net.sources, rng, rate, blk)
    if P.P:
      _peds_move(P, K, rec["x"][t0:t1, N:], rec["y"][t0:t1, N:], rec["h"][t0:t1, N:], rec["v"][t0:t1, N:],
                 rec_valid[t0:t1, N:])
    rec["x"][t0:t1, :N], rec["y"][t0:t1, :N], rec["h"][t0:t1, :N] = blk.x, blk.y, blk.h
    rec["v"][t0:t1, :N], rec_valid[t0:t1, :N] = blk.v, blk.act
    if trace is not None:
      _trace_block(trace, D, blk, max(t0, warmup) - t0, K)
  return rec, rec_valid


def _trace_block(trace: dict, D: _Drivers, blk: _Block, r0: int, K: int) -> None:
  """Appends the driver internals of block rows r0..K-1 (the recorded steps) to `trace`."""
  for r in range(r0, K):
    for name in ("s", "d", "psi", "v", "lane"):
      trace.setdefault(name, []).append(getattr(blk, name)[r])
    for name in ("gap_l", "gap_o"):
      trace.setdefault(name, []).append(getattr(D, name).copy())


def _assemble(pop: _Population, rec: dict, rec_valid, num_steps: int, rng, trace: dict | None) -> Trajectories:
  """Assemble: drivers, pedestrians, parked vehicles, static objects; overlapping tracks end; invalid steps zeroed."""
  D, P = pop.D, pop.P
  N = D.N
  K, Q = len(pop.parked), len(pop.statics)
  pL, pW, pH = _vehicle_dims(rng, K)
  pL = np.minimum(pL, 5.6)
  pW = np.minimum(pW, 2.1)
  A = N + P.P + K + Q
  x = np.zeros((A, num_steps))
  y = np.zeros((A, num_steps))
  hd = np.zeros((A, num_steps))
  valid = np.zeros((A, num_steps), bool)
  n1 = N + P.P
  x[:n1], y[:n1], hd[:n1], valid[:n1] = rec["x"].T, rec["y"].T, rec["h"].T, rec_valid.T
  stat = np.concatenate([pop.parked, pop.statics]) if K + Q else np.zeros((0, 3))
  x[n1:] = stat[:, 0:1]
  y[n1:] = stat[:, 1:2]
  hd[n1:] = stat[:, 2:3]
  valid[n1:] = True
  speed = np.zeros((A, num_steps))
  speed[:n1] = rec["v"].T
  hd = (hd + np.pi) % (2 * np.pi) - np.pi
  vx, vy = speed * np.cos(hd), speed * np.sin(hd)
  length = np.concatenate([D.length, P.length, pL, rng.uniform(0.4, 1.0, Q)])
  width = np.concatenate([D.width, P.width, pW, rng.uniform(0.4, 1.0, Q)])
  height = np.concatenate([D.height, P.height, pH, rng.uniform(0.8, 1.5, Q)])
  otype = np.concatenate([D.typ, np.full(P.P, TYPE_PEDESTRIAN), np.full(K, TYPE_VEHICLE),
                          np.full(Q, TYPE_OTHER)]).astype(np.int32)
  kind = np.concatenate([np.full(N, KIND_DRIVER), np.full(P.P, KIND_PED), np.full(K, KIND_PARKED),
                         np.full(Q, KIND_STATIC)]).astype(np.int32)
  # Last resort: a track whose box would overlap another's ends (the WOMD way: it leaves / is occluded).
  if trace is not None:
    trace["truncated"] = []
  _truncate_overlaps(x, y, hd, length, width, valid, kind, trace)
  z = ~valid
  for arr in (x, y, hd, vx, vy):
    arr[z] = 0.0
  return Trajectories(x=x, y=y, heading=hd, vx=vx, vy=vy, valid=valid, length=length, width=width, height=height,
                      object_type=otype, kind=kind)


def _box_overlap(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2):
  """bool [K]: do oriented boxes 1 and 2 (arrays [K]) overlap? Separating axes: the 4 box axes."""
  dx, dy = x2 - x1, y2 - y1
  c1, s1, c2, s2 = np.cos(h1), np.sin(h1), np.cos(h2), np.sin(h2)
  cd = np.abs(c1 * c2 + s1 * s2)  # |cos(h1 - h2)|
  sd = np.abs(s1 * c2 - c1 * s2)  # |sin(h1 - h2)|
  sep = np.abs(dx * c1 + dy * s1) > l1 / 2 + (l2 * cd + w2 * sd) / 2
  sep |= np.abs(-dx * s1 + dy * c1) > w1 / 2 + (l2 * sd + w2 * cd) / 2
  sep |= np.abs(dx * c2 + dy * s2) > l2 / 2 + (l1 * cd + w1 * sd) / 2
  sep |= np.abs(-dx * s2 + dy * c2) > w2 / 2 + (l1 * sd + w1 * cd) / 2
  return ~sep


def _truncate_overlaps(x, y, h, length, width, valid, kind, trace=None, margin: float = 0.1) -> int:
  """Ends tracks (valid = False from the first overlap on) until no two valid boxes overlap; in place.

  Boxes are grown by `margin` m so the check also holds after the float32 rounding of the protos.
  Of an overlapping pair the moving agent (driver, pedestrian) with fewer valid steps ends; parked
  vehicles and static objects are scenery and stay. Returns the number of tracks ended.
  """
  A, T = valid.shape
  Lm, Wm = length + margin, width + margin
  rad = np.hypot(Lm, Wm) / 2
  big = np.where(valid, 0.0, np.inf)
  lo_x, hi_x = (x + big).min(1) - rad, (x - big).max(1) + rad
  lo_y, hi_y = (y + big).min(1) - rad, (y - big).max(1) + rad
  iu, ju = np.triu_indices(A, 1)
  m = (lo_x[iu] < hi_x[ju]) & (lo_x[ju] < hi_x[iu]) & (lo_y[iu] < hi_y[ju]) & (lo_y[ju] < hi_y[iu])
  m &= ~((kind[iu] >= KIND_PARKED) & (kind[iu] != KIND_PED) & (kind[ju] >= KIND_PARKED) & (kind[ju] != KIND_PED))
  iu, ju = iu[m], ju[m]
  ended = 0
  for _ in range(64):
    near = valid[iu] & valid[ju] & (np.hypot(x[iu] - x[ju], y[iu] - y[ju]) < (rad[iu] + rad[ju])[:, None])
    p, t = np.nonzero(near)
    if len(p) == 0:
      return ended
    a, b = iu[p], ju[p]
    hit = _box_overlap(x[a, t], y[a, t], h[a, t], Lm[a], Wm[a], x[b, t], y[b, t], h[b, t], Lm[b], Wm[b])
    if not hit.any():
      return ended
    k = np.nonzero(hit)[0]
    k = k[np.argmin(t[k])]  # the earliest overlap first; the others are re-checked
    a, b, t0 = int(a[k]), int(b[k]), int(t[k])
    mover = lambda i: kind[i] in (KIND_DRIVER, KIND_PED)
    if mover(a) != mover(b):
      victim = a if mover(a) else b
    else:
      victim = a if (valid[a].sum(), a) < (valid[b].sum(), b) else b
    valid[victim, t0:] = False
    ended += 1
    if trace is not None:
      trace["truncated"].append((victim, a + b - victim, t0))
  raise RuntimeError("overlapping tracks could not be resolved")  # pragma: no cover


def _drop_spawn_overlaps(D: _Drivers, n0: int, gap: float = 1.0, side: float = 0.2):
  """Initial drivers whose boxes (grown by `gap` m front and back, `side` m sideways) overlap: the later ones go.

  Spawn spacing does not know the vehicle lengths, so two long vehicles can be placed too close.
  """
  i, j = np.triu_indices(n0, 1)
  rad = np.hypot(D.length + 2 * gap, D.width + 2 * side) / 2
  near = np.hypot(D.x[i] - D.x[j], D.y[i] - D.y[j]) < rad[i] + rad[j]
  i, j = i[near], j[near]
  Lg, Wg = D.length + 2 * gap, D.width + 2 * side
  hit = _box_overlap(D.x[i], D.y[i], D.h[i], Lg[i], Wg[i], D.x[j], D.y[j], D.h[j], Lg[j], Wg[j])
  for a, b in zip(i[hit].tolist(), j[hit].tolist()):
    if D.active[a] and D.active[b]:
      D.active[b] = False


def _route_pose(D: _Drivers, L: roads.LaneTable, idx: np.ndarray, ahead: float):
  """(x, y) of the point `ahead` metres further along the routes of drivers idx (two lane hops at most)."""
  lane = np.maximum(D.route[idx, 0], 0)
  s = D.s[idx] + ahead
  for k in (1, 2):
    nxt = D.route[idx, k]
    over = (s > L.length[lane]) & (nxt >= 0)
    s = np.where(over, s - L.length[lane], s)
    lane = np.where(over, nxt, lane)
  x, y, _ = _pose(L, lane, s)
  return x, y


def _update_pose(D: _Drivers, L: roads.LaneTable):
  x, y, h = _pose(L, np.maximum(D.route[:, 0], 0), D.s)
  D.x, D.y = x - np.sin(h) * D.d, y + np.cos(h) * D.d
  D.h = h + D.psi


def _perceive(D: _Drivers, L: roads.LaneTable, st_row, t: int, P: _Peds):
  """Decision inputs at 5 Hz: leader gap and speed, the nearest stop obstacle, the desired speed.

  Sets D.gap_l, D.v_l, D.lead_id, D.gap_o, D.v0e ([N]) and D._sorted, and steps the junction state
  (stop-sign counts and releases, the amber decision).
  """
  lane = np.maximum(D.route[:, 0], 0)
  half = D.length / 2
  gap_l, v_l, lead_id, D._sorted = _route_leaders(D, L, lane, half)
  c, Dj = _next_junction(D, L)
  cc = np.maximum(c, 0)
  # A new junction ahead starts its stop-sign wait afresh.
  newc = c != D.c_prev
  D.released &= ~newc
  D.stop_cnt[newc] = 0
  D.c_prev = c.copy()
  v0 = _desired_speed(D)

  # --- Stop lines: signals (with the amber dilemma) and stop signs.
  gline = Dj - half - 1.0
  before = gline > -0.6
  sg = _signal_ahead(D, L, c, cc, Dj, gline, before, st_row)
  D.amber_go, D.amber_dec = sg.amber_go, sg.amber
  stop_ctrl, D.stop_cnt, rel = _stop_sign_ahead(D, L, c, cc, gline, before)
  D.released |= rel
  D.commit_t = np.where(rel, float(t), D.commit_t)
  # The command is held for a decision period: aim short by the distance covered in half of it.
  gap_o = np.where(sg.stop | stop_ctrl, np.maximum(gline - D.v * (0.5 * DECIDE_EVERY * DT), 0.0) + D.s0, _INF)

  # --- Junction conflicts, the probe inside junctions, pedestrians: each can only shorten gap_o.
  committed = np.where(sg.has_sig, (sg.st == sig.GO) | (sg.st == sig.ARROW_GO) | (sg.amber & sg.amber_go) | ~before,
                       np.where(L.stop_ctrl[cc], D.released | ~before, True)) & (c >= 0)
  jc = _junction_conflicts(D, L, c, Dj, half, committed)
  gap_o[jc.near] = np.minimum(gap_o[jc.near], jc.gap_yield)
  jn, gap_probe = _junction_probe(D, c, Dj, half)
  gap_o[jn] = np.minimum(gap_o[jn], gap_probe)
  use_div = jc.gap_div < gap_l
  gap_l = np.where(use_div, jc.gap_div, gap_l)
  v_l = np.where(use_div, jc.v_div, v_l)
  lead_id = np.where(use_div, jc.id_div, lead_id)
  cl, gap_ped = _pedestrians_ahead(D, L, P, half)
  gap_o[cl] = np.minimum(gap_o[cl], gap_ped)

  D.gap_l, D.v_l, D.lead_id, D.gap_o, D.v0e = gap_l, v_l, lead_id, gap_o, v0


def _route_leaders(D: _Drivers, L: roads.LaneTable, lane, half):
  """(gap_l, v_l, lead_id) [N] of the leader on each route (_INF / 0 / -1 for none) and the sorted
  entries (lane, s, id) that `_enter` reuses.

  Entries are sorted by (lane, s); lane-changers also occupy their old lane (at the same fraction).
  """
  N = D.N
  act = D.active
  s, v = D.s, D.v
  ids = np.nonzero(act)[0]
  gid = np.nonzero(act & D.chg)[0]
  ent_id = np.concatenate([ids, gid])
  ent_lane = np.concatenate([lane[ids], D.prev_lane[gid]])
  ent_s = np.concatenate([s[ids], s[gid] * L.length[D.prev_lane[gid]] / L.length[lane[gid]]])
  key = ent_lane * 1.0e5 + ent_s
  order = np.argsort(key, kind="stable")
  sl, ss, sid = ent_lane[order], ent_s[order], ent_id[order]
  ne = len(order)
  rank = np.empty(ne, np.int64)
  rank[order] = np.arange(ne)
  gap_l = np.full(N, _INF)
  v_l = np.zeros(N)
  lead_id = -np.ones(N, np.int64)
  if ne:
    r = rank[:len(ids)] + 1
    rc = np.minimum(r, ne - 1)
    same = (r < ne) & (sl[rc] == lane[ids])
    gap_l[ids] = np.where(same, ss[rc] - s[ids], _INF)
    lead = np.where(same, sid[rc], 0)
    first_s = np.full(L.num_lanes, _INF)
    first_id = np.zeros(L.num_lanes, np.int64)
    fp = np.flatnonzero(np.concatenate([[True], sl[1:] != sl[:-1]]))
    first_s[sl[fp]] = ss[fp]
    first_id[sl[fp]] = sid[fp]
    rt = D.route[ids, 1:4]
    fs = np.where(rt >= 0, first_s[np.maximum(rt, 0)], _INF)
    dist = D.cum[ids, 1:4] + fs - s[ids][:, None]
    has = dist < _INF / 2
    kk = np.argmax(has, 1)
    dk = dist[np.arange(len(ids)), kk]
    lk = first_id[np.maximum(rt[np.arange(len(ids)), kk], 0)]
    use_next = ~same & has.any(1)
    gap_l[ids] = np.where(use_next, dk, gap_l[ids])
    lead = np.where(use_next, lk, lead)
    ok = same | use_next
    gap_l[ids] = np.where(ok, gap_l[ids] - half[ids] - half[lead], _INF)
    v_l[ids] = np.where(ok, v[lead], 0.0)
    lead_id[ids] = np.where(ok, lead, -1)
  return gap_l, v_l, lead_id, (sl, ss, sid)


def _next_junction(D: _Drivers, L: roads.LaneTable):
  """(c, Dj) [N]: the next junction lane on each active route within 160 m (-1 none), and the route
  distance from the driver to its start."""
  N = D.N
  rj = L.junction[np.maximum(D.route, 0)] & (D.route >= 0)
  kj = np.argmax(rj, 1)
  c = np.where(rj.any(1), D.route[np.arange(N), kj], -1)
  Dj = D.cum[np.arange(N), kj] - D.s
  c = np.where((Dj < 160.0) & D.active, c, -1)
  return c, Dj


def _desired_speed(D: _Drivers):
  """v0 [N]: lane speed limits and anticipated curve caps along the route (braking at b to each)."""
  cap = D.cap
  dist_k = np.maximum(D.cum - D.s[:, None], 0.0)
  dist_k[:, 0] = 0.0
  v0 = np.sqrt(cap ** 2 + 2.0 * D.b[:, None] * dist_k).min(1)
  return np.minimum(np.maximum(v0, 0.5), 33.0)


@dataclasses.dataclass(frozen=True)
class _SignalAhead:
  """The signal at each driver's next junction lane (arrays [N]).

  Attributes:
    has_sig: the lane is signalised; st: its state (sig.*, 0 without a signal); amber: it shows amber;
    amber_go: the driver decided to run this amber; stop: the driver must stop for the signal.
  """
  has_sig: np.ndarray
  st: np.ndarray
  amber: np.ndarray
  amber_go: np.ndarray
  stop: np.ndarray


def _signal_ahead(D: _Drivers, L: roads.LaneTable, c, cc, Dj, gline, before, st_row) -> _SignalAhead:
  """Signal states ahead and the amber dilemma: a new amber is run when stopping would need more than bdil."""
  v = D.v
  col = L.signal_col[cc]
  has_sig = (c >= 0) & (col >= 0)
  st = np.where(has_sig, st_row[np.maximum(col, 0)], 0)
  red = (st == sig.STOP) | (st == sig.ARROW_STOP)
  amber = (st == sig.CAUTION) | (st == sig.ARROW_CAUTION)
  new_amber = amber & ~D.amber_dec
  amber_go = np.where(new_amber, v * v / (2.0 * np.maximum(gline, 0.1)) > D.bdil, D.amber_go & amber)
  # A slow vehicle whose bumper overshot the line but whose centre has not reached the stop point waits
  # (on red, and on an amber it did not decide to run).
  creep = (red | (amber & ~amber_go)) & (Dj > 0.0) & (v < 3.0)
  stop = has_sig & ((before & (red | (amber & ~amber_go))) | creep)
  return _SignalAhead(has_sig=has_sig, st=st, amber=amber, amber_go=amber_go, stop=stop)


def _stop_sign_ahead(D: _Drivers, L: roads.LaneTable, c, cc, gline, before):
  """(stop, stop_cnt, released) [N]: who must stop at a stop sign, the updated counts of decisions spent
  stopped at the line, and who is released now (the count reached the driver's stop_need)."""
  stop_ctrl = (c >= 0) & L.stop_ctrl[cc] & before & ~D.released
  at_line = stop_ctrl & (gline < 3.0) & (D.v < 0.3)
  stop_cnt = np.where(at_line, D.stop_cnt + 1, D.stop_cnt)
  rel = stop_ctrl & (stop_cnt >= D.stop_need)
  return stop_ctrl & ~rel, stop_cnt, rel


@dataclasses.dataclass(frozen=True)
class _Conflicts:
  """Junction conflicts among drivers near a junction.

  Attributes:
    near: i64 [n] drivers that were checked (empty when fewer than two); gap_yield: f64 [n] their stop
      gap for yielding to crossing traffic (_INF + s0 when none).
    gap_div, v_div, id_div: [N] gap to, speed and index of the vehicle ahead on a diverging lane
      (_INF / 0 / -1 for none).
  """
  near: np.ndarray
  gap_yield: np.ndarray
  gap_div: np.ndarray
  v_div: np.ndarray
  id_div: np.ndarray


def _junction_conflicts(D: _Drivers, L: roads.LaneTable, c, Dj, half, committed) -> _Conflicts:
  """Crossing conflicts (yield to a vehicle in the zone, or a committed one with priority arriving within
  tgap) and diverging lanes (follow the vehicle already on the shared start) among drivers near a junction."""
  N = D.N
  v = D.v
  near = np.nonzero((c >= 0) & (Dj < 20.0 + 6.0 * v))[0]
  gap_div = np.full(N, _INF)
  v_div = np.zeros(N)
  id_div = -np.ones(N, np.int64)
  if len(near) <= 1:
    return _Conflicts(near=near[:0], gap_yield=np.zeros(0), gap_div=gap_div, v_div=v_div, id_div=id_div)
  ci, Di, hi, vi = c[near], Dj[near], half[near], v[near]
  flat = (ci[:, None] * L.num_lanes + ci[None, :]).ravel()
  shp = (len(ci), len(ci))
  ct = L.conflict.ravel()[flat].reshape(shp)
  zi_in = L.zin.ravel()[flat].reshape(shp)
  zi_out = L.zout.ravel()[flat].reshape(shp)
  front_i = Di[:, None] + zi_in - hi[:, None]
  front_j = front_i.T
  occ_j = (front_j < 0.0) & (Di[None, :] + zi_out.T + hi[None, :] > 0.0)
  pr = L.prio[ci]
  ctm = D.commit_t[near]
  ii = near
  prio_j = (pr[None, :] > pr[:, None]) | ((pr[None, :] == pr[:, None]) & (
      (ctm[None, :] < ctm[:, None]) | ((ctm[None, :] == ctm[:, None]) & (ii[None, :] < ii[:, None]))))
  tj = np.maximum(front_j, 0.0) / np.maximum(vi[None, :], 1.0)
  yld = (ct == roads.CONFLICT_CROSS) & (front_i >= 0.0) & (
      occ_j | (committed[near][None, :] & prio_j & (tj < D.tgap[near][:, None])))
  gy = np.where(yld, front_i - 0.5, _INF).min(1)
  gap_yield = np.maximum(gy, 0.0) + D.s0[near]
  dd = Di[:, None] - Di[None, :]
  div = (ct == roads.CONFLICT_DIVERGE) & (Di[None, :] <= 0.0) & (-Di[None, :] - hi[None, :] < zi_out.T) & (dd > 0)
  gd = np.where(div, dd - hi[:, None] - hi[None, :], _INF)
  jd = np.argmin(gd, 1)
  gap_div[near] = gd[np.arange(len(near)), jd]
  v_div[near] = vi[jd]
  id_div[near] = near[jd]
  return _Conflicts(near=near, gap_yield=gap_yield, gap_div=gap_div, v_div=v_div, id_div=id_div)


def _junction_probe(D: _Drivers, c, Dj, half):
  """(jn, gap) [n]: the safety net inside junctions. Drivers within 15 m of one probe ahead of their bumper;
  a probe that would enter another vehicle's box gives a stop gap (_INF when clear; empty for fewer than two)."""
  jn = np.nonzero((c >= 0) & (Dj < 15.0))[0]
  if len(jn) <= 1:
    return jn[:0], np.zeros(0)
  reach = 1.5 + 1.0 * D.v[jn]
  xj, yj = D.x[jn], D.y[jn]
  ch, sh = np.cos(D.h[jn]), np.sin(D.h[jn])
  hj, wj = half[jn], D.width[jn] / 2
  # Probes at the bumper and 0.5 / 1.0 reach ahead of it, all at once: [3 probes, n probing, n others].
  fr = np.array([0.0, 0.5, 1.0])[:, None]
  dist = hj[None, :] + fr * reach[None, :]
  rx = (xj + ch * dist)[:, :, None] - xj[None, None, :]
  ry = (yj + sh * dist)[:, :, None] - yj[None, None, :]
  lon = rx * ch + ry * sh
  lat = ry * ch - rx * sh
  inside = (np.abs(lon) < hj + 0.3) & (np.abs(lat) < (wj[None, :] + wj[:, None] + 0.3))
  inside[:, np.arange(len(jn)), np.arange(len(jn))] = False
  any_in = inside.any(2)  # [3, n]
  hit_d = np.where(any_in[0], 0.0, np.where(any_in[1], 0.5 * reach, np.where(any_in[2], reach, _INF)))
  return jn, np.where(hit_d < _INF, np.maximum(hit_d - 0.3, 0.0) + D.s0[jn], _INF)


def _pedestrians_ahead(D: _Drivers, L: roads.LaneTable, P: _Peds, half):
  """(cl, gap) [n]: active drivers within 20 m of a crossing pedestrian and their stop gap to the first one
  in the path ahead (two route segments, to 8 m and 22 m; _INF when the path is clear)."""
  N = D.N
  px, py = P.x, P.y
  pa = P.active & P.crosser & ~P.wait if P.P else P.active
  close = np.zeros(N, bool)
  if P.P and pa.any():
    close = D.active & (((D.x[:, None] - px[None, pa]) ** 2 + (D.y[:, None] - py[None, pa]) ** 2).min(1) < 20.0 ** 2)
  cl = np.nonzero(close)[0]
  if len(cl) == 0:
    return cl, np.zeros(0)
  nc = len(cl)
  best = np.full(nc, _INF)
  xa, ya, base = D.x[cl], D.y[cl], np.zeros(nc)
  for ahead in (8.0, 22.0):
    xb, yb = _route_pose(D, L, cl, ahead)
    sx, sy = xb - xa, yb - ya
    sl2 = np.maximum(sx * sx + sy * sy, 1e-6)
    rx, ry = px[None, :] - xa[:, None], py[None, :] - ya[:, None]
    tt = (rx * sx[:, None] + ry * sy[:, None]) / sl2[:, None]
    lat = np.abs(rx * sy[:, None] - ry * sx[:, None]) / np.sqrt(sl2)[:, None]
    hit = pa[None, :] & (tt > 0.0) & (tt <= 1.0) & (lat < D.width[cl, None] / 2 + 1.2)
    along = base[:, None] + tt * np.sqrt(sl2)[:, None]
    best = np.minimum(best, np.where(hit, along, _INF).min(1))
    xa, ya, base = xb, yb, base + np.sqrt(sl2)
  return cl, np.where(best < _INF, np.maximum(best - half[cl] - 1.5, 0.0) + D.s0[cl], _INF)


def _control(D: _Drivers, first: bool, rng):
  """IDM acceleration command (held until the next decision), with human noise and a jerk limit."""
  N = D.N
  v = D.v
  z_l = _idm_term(v, D.gap_l, v - D.v_l, D.s0, D.T, D.amax, D.b)
  z_o = _idm_term(v, D.gap_o, v, D.s0, D.T, D.amax, D.b)
  acc = D.amax * (1.0 - (v / D.v0e) ** 4 - np.maximum(z_l, z_o))
  if first:
    # Start in a steady state: speeds consistent with the gap ahead and the stop lines.
    g = np.minimum(D.gap_l, D.gap_o) - D.s0
    v_eq = np.maximum(np.minimum(g / D.T, np.sqrt(2.0 * 1.5 * np.maximum(g, 0.0))), 0.0)
    D.v = np.minimum(D.v0e * rng.uniform(0.85, 1.0, N), v_eq)
    D.v[D.v < 0.5] = 0.0
    acc = np.zeros(N)
  period = DT * DECIDE_EVERY
  D.noise += -D.noise * period / 1.5 + D.noise_s * math.sqrt(period) * 1.2 * rng.standard_normal(N)
  acc = acc + np.where(D.v > 1.0, D.noise, 0.0)
  lo = np.maximum(D.a - 1.5 * DECIDE_EVERY, -7.0)
  hi = np.minimum(D.a + 0.15 * DECIDE_EVERY, D.amax * 1.2)
  D.a = np.minimum(np.maximum(acc, lo), hi)
  D.wander += -D.wander * period / 4.0 + 0.05 * math.sqrt(period) * rng.standard_normal(N)


class _Block:
  """Per-step records of one block of K steps (attributes [K, n] arrays or lists of K arrays)."""

  def __init__(self, **kw):
    self.__dict__.update(kw)


def _blocks(T: int):
  """(t0, t1) step ranges of the decision periods (MOBIL_EVERY is a multiple of DECIDE_EVERY)."""
  starts = list(range(0, T, DECIDE_EVERY))
  return list(zip(starts, starts[1:] + [T]))


def _integrate_block(D: _Drivers, L: roads.LaneTable, K: int) -> _Block:
  """K steps of 0.1 s: the held acceleration, lateral control, lane transitions; then all K poses at once.

  Lateral: pure pursuit on the Frenet offset; the relative heading turns kinematically. A route that
  ends leaves the scene. Returns x, y, h, v, act, s, d, psi, lane, all [K, N].
  """
  # Speeds under the held acceleration, and everything that does not depend on the lateral state, at once.
  k = np.arange(1, K + 1, dtype=np.float64)[:, None]
  V = np.maximum(D.v[None, :] + k * (D.a * DT)[None, :], 0.0)  # [K, N]
  Vp = np.concatenate([D.v[None, :], V[:-1]])
  DS = 0.5 * (Vp + V) * DT
  LOOK = np.minimum(np.maximum(2.2 * V, 8.0), 38.0)
  DMAX = np.minimum(0.035, (DT * 0.18) * V)
  target = np.minimum(np.maximum(D.wander, -0.3), 0.3) * D.is_car
  d, psi = D.d, D.psi
  Dl = np.empty((K, D.N))
  PSI = np.empty((K, D.N))
  for j in range(K):
    dm = DMAX[j]
    psi = psi + np.minimum(np.maximum(np.arctan2(target - d, LOOK[j]) - psi, -dm), dm)
    d = d + DS[j] * np.sin(psi)
    Dl[j], PSI[j] = d, psi
  S = D.s[None, :] + np.cumsum(DS * np.cos(PSI), 0)  # [K, N] along the lane at the block start
  # Lane transitions along the route (s is re-based on the lane reached); a route that ends leaves the scene.
  act = D.active
  cur_len = L.length[np.maximum(D.route[:, 0], 0)]
  lane = np.repeat(D.route[None, :, 0], K, 0)
  ACT = np.repeat(act[None], K, 0)
  idx = np.nonzero(act & (S[-1] > cur_len))[0]
  if len(idx):
    R, C = D.route[idx], D.cum[idx]  # [n, ROUTE]
    Sx = S[:, idx]  # [K, n]
    hop = (Sx[:, :, None] > C[None, :, 1:]).sum(2)  # route lanes whose start has been passed
    last = (R >= 0).sum(1) - 1
    ar = np.arange(len(idx))
    ended = Sx > C[ar, last] + L.length[R[ar, last]]
    ACT[:, idx] &= ~ended
    lane[:, idx] = R[ar[None, :], hop]
    S[:, idx] = Sx - C[ar[None, :], hop]
    for h in range(1, int(hop[-1].max()) + 1):
      D.advance(idx[hop[-1] >= h])
    act = ACT[-1].copy()
  s = S[-1].copy()
  v = V[-1]
  D.v, D.d, D.psi, D.s, D.active = v, d, psi, s, act.copy()
  D.cool -= K
  D.chg &= (np.abs(Dl) > 0.6).all(0)
  x, y, h = _pose(L, np.maximum(lane, 0).ravel(), S.ravel())
  h = h.reshape(K, -1)
  x = x.reshape(K, -1) - np.sin(h) * Dl
  y = y.reshape(K, -1) + np.cos(h) * Dl
  h = h + PSI
  D.x, D.y, D.h = x[-1], y[-1], h[-1]
  return _Block(x=x, y=y, h=h, v=V, act=ACT, s=S, d=Dl, psi=PSI, lane=lane)


def _mobil_enter(D: _Drivers, L: roads.LaneTable, sources, rng, rate: float, blk: _Block):
  """MOBIL lane changes and new entries after the last step of a block (its last record row is redone)."""
  _mobil(D, L)
  _enter(D, L, sources, rng, rate)
  _update_pose(D, L)
  blk.x[-1], blk.y[-1], blk.h[-1], blk.v[-1], blk.act[-1] = D.x, D.y, D.h, D.v, D.active


def _mobil(D: _Drivers, L: roads.LaneTable):
  """MOBIL lane changes (every MOBIL_EVERY steps): incentive beyond a threshold, safe for the new follower."""
  lane = np.maximum(D.route[:, 0], 0)
  ids = np.nonzero(D.active)[0]
  gid = np.nonzero(D.active & D.chg)[0]
  ent_id = np.concatenate([ids, gid])
  ent_lane = np.concatenate([lane[ids], D.prev_lane[gid]])
  ent_s = np.concatenate([D.s[ids], D.s[gid] * L.length[D.prev_lane[gid]] / L.length[lane[gid]]])
  order = np.argsort(ent_lane * 1.0e5 + ent_s, kind="stable")
  sl, ss, sid = ent_lane[order], ent_s[order], ent_id[order]
  if len(sl) == 0:
    return
  ok = (D.active & ~D.chg & (D.cool <= 0) & (D.typ == TYPE_VEHICLE) & (D.length < 6.5) & ~L.junction[lane]
        & ~L.no_change[lane]
        & (D.s < L.length[lane] - 35.0) & (D.s > 15.0) & (D.v > 2.0))
  cand = np.nonzero(ok)[0]
  if len(cand) == 0:
    return
  key = sl * 1.0e5 + ss
  best_gain = np.full(len(cand), -_INF)
  best_lane = -np.ones(len(cand), np.int64)
  v, s = D.v, D.s
  # Current acceleration with the present leader (same-lane / route leader computed this step).
  for nb_tab, bias in ((L.left_nb, 0.0), (L.right_nb, 0.1)):
    tgt = nb_tab[lane[cand]]
    good = (tgt >= 0)
    tgt_c = np.maximum(tgt, 0)
    good &= ~L.junction[tgt_c] & ~L.no_change[tgt_c] & ~L.bike[tgt_c]
    if not good.any():
      continue
    s_new = s[cand] * L.length[tgt_c] / L.length[lane[cand]]
    pos = np.searchsorted(key, tgt_c * 1.0e5 + s_new)
    pl = np.minimum(pos, len(sl) - 1)
    pf = np.maximum(pos - 1, 0)
    has_l = (pos < len(sl)) & (sl[pl] == tgt_c)
    has_f = (pos > 0) & (sl[pf] == tgt_c)
    jl, jf = sid[pl], sid[pf]
    sf = ss[pf]
    # No follower on the target lane: the last vehicle on its predecessor lane follows.
    pr = L.pred[tgt_c]
    pp = np.maximum(np.searchsorted(key, np.maximum(pr, 0) * 1.0e5 + 9.9e4) - 1, 0)
    has_p = ~has_f & (pr >= 0) & (sl[pp] == pr)
    jf = np.where(has_p, sid[pp], jf)
    sf = np.where(has_p, ss[pp] - L.length[np.maximum(pr, 0)], sf)
    has_f = has_f | has_p
    gl = np.where(has_l, ss[pl] - s_new - D.length[cand] / 2 - D.length[jl] / 2, _INF)
    gf = np.where(has_f, s_new - sf - D.length[cand] / 2 - D.length[jf] / 2, _INF)
    ci = cand
    v0 = np.clip(L.speed_mph[tgt_c] * 0.44704 * D.v0f[ci], 1.0, 33.0)
    a_new = D.amax[ci] * (1 - (v[ci] / v0) ** 4 - _idm_term(v[ci], gl, v[ci] - np.where(has_l, v[jl], 0.0),
                                                               D.s0[ci], D.T[ci], D.amax[ci], D.b[ci]))
    a_old = D.a[ci]
    af = np.where(has_f, D.amax[jf] * (1 - _idm_term(v[jf], gf, v[jf] - v[ci], D.s0[jf], D.T[jf], D.amax[jf],
                                                       D.b[jf])), 0.0)
    safe = good & (gl > 3.0 + 0.3 * v[ci]) & (gf > 4.0 + 0.5 * np.where(has_f, v[jf], 0.0)) & (af > -1.5)
    gain = a_new - a_old + 0.2 * np.minimum(af, 0.0) + bias
    take = safe & (gain > D.lc_thr[ci]) & (gain > best_gain)
    best_gain = np.where(take, gain, best_gain)
    best_lane = np.where(take, tgt_c, best_lane)
  used = set()
  for k in np.nonzero(best_lane >= 0)[0]:
    i, nl = int(cand[k]), int(best_lane[k])
    if nl in used:
      continue
    used.add(nl)
    ol = int(lane[i])
    s_new = D.s[i] * L.length[nl] / L.length[ol]
    xo, yo, ho = _pose(L, np.array([ol]), np.array([D.s[i]]))
    xn, yn, hn = _pose(L, np.array([nl]), np.array([s_new]))
    px, py = xo[0] - math.sin(ho[0]) * D.d[i], yo[0] + math.cos(ho[0]) * D.d[i]
    # One Newton step puts s_new at the foot point, so the pose is unchanged by the switch.
    s_new += math.cos(hn[0]) * (px - xn[0]) + math.sin(hn[0]) * (py - yn[0])
    xn, yn, hn = _pose(L, np.array([nl]), np.array([s_new]))
    D.d[i] = -math.sin(hn[0]) * (px - xn[0]) + math.cos(hn[0]) * (py - yn[0])
    D.psi[i] = D.psi[i] + float(ho[0] - hn[0])
    D.s[i] = s_new
    D.prev_lane[i] = ol
    D.chg[i] = True
    D.cool[i] = int(D.rng.integers(40, 90))
    D.set_route(i, nl)


def _enter(D: _Drivers, L: roads.LaneTable, sources, rng, rate: float):
  """New vehicles appear at the upstream ends of source lanes when there is room."""
  pool = np.nonzero(~D.born)[0]
  if len(pool) == 0 or len(sources) == 0 or not hasattr(D, "_sorted"):
    return
  cur = np.where(D.active, D.route[:, 0], -1)
  k = 0
  for l in rng.permutation(sources):
    if k >= len(pool) or rng.random() > rate * 1.0:
      continue
    on = (cur == l) | (D.active & D.chg & (D.prev_lane == l))
    first = D.s[on].min() if on.any() else _INF
    if first < 22.0:
      continue
    i = int(pool[k])
    k += 1
    D.set_route(i, int(l))
    D.s[i] = 0.0
    gap = first - 10.0
    v0 = L.speed_mph[l] * 0.44704 * D.v0f[i]
    D.v[i] = float(min(v0, max(gap - D.s0[i], 0.0) / D.T[i], 33.0)) * float(rng.uniform(0.85, 1.0))
    D.a[i] = 0.0
    D.active[i] = True
    D.born[i] = True


def _peds_decide(P: _Peds, dact, dx, dy, dh, dv, dlen, dwid, walk_row, rng):
  """Who may start crossing and who is blocked (5 Hz), from the drivers' state (arrays [N]) at this step."""
  x, y, h = P.x, P.y, P.h
  ia = np.nonzero(dact)[0]
  vx, vy = dx[ia], dy[ia]
  # Waiting crossers start on a walk phase when no vehicle is close.
  wi = np.nonzero(P.wait & P.active)[0]
  if len(wi):
    if len(ia):
      d = np.sqrt((x[wi, None] - vx[None, :]) ** 2 + (y[wi, None] - vy[None, :]) ** 2)
      clear = (d > 10.0 + 3.5 * dv[ia][None, :]).all(1)
    else:
      clear = np.ones(len(wi), bool)
    ok = walk_row[P.path_cw[P.path[wi]]] & clear & (rng.random(len(wi)) < 0.5)
    P.wait[wi[ok]] = False
  # Anything just ahead (vehicles within a wider reach, other pedestrians close) stops a pedestrian.
  mv = np.nonzero(P.active & (P.v_des > 0) & ~P.wait)[0]
  P.blocked[:] = False
  if len(mv):
    c, s_ = np.cos(h[mv]), np.sin(h[mv])
    # Vehicles: would the pedestrian be inside a (0.7 m inflated) vehicle box 0.5 s + 0.8 m ahead?
    near_v = ia[((x[mv, None] - dx[ia][None, :]) ** 2 + (y[mv, None] - dy[ia][None, :]) ** 2).min(0)
                < 20.0 ** 2] if len(ia) else ia
    if len(near_v):
      ia, vx, vy = near_v, dx[near_v], dy[near_v]
      look = 0.8 + 0.5 * P.v[mv] + 0.4
      qx, qy = x[mv] + c * look, y[mv] + s_ * look
      vh = dh[ia]
      cv, sv = np.cos(vh), np.sin(vh)
      sweep = 0.75 * dv[ia][None, :]  # the box extended by the vehicle's next 1.5 s of travel
      blocked_v = np.zeros(len(mv), bool)
      for frac in (0.0, 1.0):
        px_, py_ = x[mv] + (qx - x[mv]) * frac, y[mv] + (qy - y[mv]) * frac
        rx, ry = px_[:, None] - vx[None, :], py_[:, None] - vy[None, :]
        lon = rx * cv[None, :] + ry * sv[None, :] - sweep
        lat = -rx * sv[None, :] + ry * cv[None, :]
        blocked_v |= ((np.abs(lon) < dlen[ia][None, :] / 2 + 0.7 + sweep)
                      & (np.abs(lat) < dwid[ia][None, :] / 2 + 0.7)).any(1)
      P.blocked[mv] = blocked_v
    pa = np.nonzero(P.active)[0]
    rx, ry = x[pa][None, :] - x[mv, None], y[pa][None, :] - y[mv, None]
    dx_ = rx * c[:, None] + ry * s_[:, None]
    dy_ = -rx * s_[:, None] + ry * c[:, None]
    P.blocked[mv] |= ((dx_ > 0.0) & (dx_ < 1.3 + P.v[mv, None]) & (np.abs(dy_) < 0.9)
                      & (pa[None, :] != mv[:, None])).any(1)


def _peds_move(P: _Peds, K: int, ox, oy, oh, ov, oact):
  """K pedestrian steps of 0.1 s (only walkers and crossers move); all K poses are looked up at once.

  Writes the K per-step records into ox, oy, oh (heading), ov, oact ([K, P] views).
  """
  ox[:], oy[:], oh[:], ov[:], oact[:] = P.x, P.y, P.heading, P.v, P.active
  m = P.movers
  if len(m) == 0:
    return
  v_des = np.where(P.wait[m] | P.blocked[m], 0.0, P.v_des[m])
  v, s = P.v[m], P.s[m]
  V = np.empty((K, len(m)))
  S = np.empty((K, len(m)))
  for k in range(K):
    v_new = np.maximum(v + np.minimum(np.maximum((v_des - v) * (DT / 0.5), -2.5 * DT), DT), 0.0)
    s = s + 0.5 * DT * (v + v_new)
    v = V[k] = v_new
    S[k] = s
  act = P.active[m] & (S < P.paths.length[P.path[m]] - 0.05)
  act = np.logical_and.accumulate(act, 0)
  x, y, h = _pose(P.paths, np.tile(P.path[m], K), S.ravel())
  h = h.reshape(K, -1)
  lat = P.lat[m]
  x = x.reshape(K, -1) - np.sin(h) * lat
  y = y.reshape(K, -1) + np.cos(h) * lat
  hd = np.empty((K, len(m)))
  h_prev, heading = P.h[m], P.heading[m]
  for k in range(K):
    heading = heading + np.minimum(np.maximum((h_prev - heading + np.pi) % (2 * np.pi) - np.pi, -0.12), 0.12)
    hd[k] = heading
    h_prev = h[k]
  P.s[m], P.v[m], P.active[m], P.heading[m] = s, v, act[-1], heading
  P.x[m], P.y[m], P.h[m] = x[-1], y[-1], h[-1]
  ox[:, m], oy[:, m], oh[:, m], ov[:, m], oact[:, m] = x, y, hd, V, act
