"""Road networks of the synthetic world: parametrised families, composed at random, and the lane graph.

Families: straight or curved multi-lane corridors (1-4 lanes per direction, medians, bike lanes,
parking strips), signalised 4-way intersections (turn bays), stop-controlled 4-way and T junctions,
and on-ramp merges. Everything is built in a local frame centred near the origin (metres); the
generator rotates and shifts the scene into a WOMD-like global frame afterwards.

Right-hand traffic. Along a road's reference line the forward lanes lie on its right (negative
left-normal offsets), the backward lanes on its left. Road edges are wound with the drivable area on
their LEFT (the WOSAC off-road convention); median islands are closed and wound clockwise.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from decompgail_jax.data.synthetic import geometry as geo

# map_pb2 enums.
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
LINE_BROKEN_WHITE, LINE_SOLID_WHITE = 1, 2
LINE_BROKEN_YELLOW, LINE_SOLID_YELLOW, LINE_SOLID_DOUBLE_YELLOW = 4, 6, 7
EDGE_BOUNDARY, EDGE_MEDIAN = 1, 2
TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT = 0, 1, 2
CONFLICT_NONE, CONFLICT_CROSS, CONFLICT_DIVERGE = 0, 1, 2

PARK_WIDTH = 2.4
SIDEWALK_OFFSET = 2.5  # pedestrian paths run this far outside the road edge
A_LAT = 2.2  # comfortable lateral acceleration (m/s^2) that sets the curve speed caps
MAX_EXITS = 4
FAMILIES = ("corridor", "signal4", "stop4", "stopT", "merge")
FAMILY_P = (0.25, 0.35, 0.15, 0.10, 0.15)


@dataclasses.dataclass(frozen=True)
class LaneTable:
  """All lanes of a network, points flat (L lanes, P points in all, uniformly spaced per lane).

  Attributes:
    pts: f64 [P, 2]; hdg: f64 [P] (per-vertex heading, unwrapped along each lane).
    start, count: i64 [L] (lane l is pts[start[l]:start[l]+count[l]]); ds, length: f64 [L].
    lane_type: i32 [L] (map_pb2 LaneType); speed_mph: f64 [L]; v_cap: f64 [L] (curve speed cap, m/s).
    junction: bool [L] (lane inside a junction / merge zone); junction_id: i32 [L] (-1 outside).
    turn: i32 [L] (TURN_*); prio: f64 [L] (right of way inside the junction, higher wins).
    group: i32 [L] (signal phase group, -1 unsignalised); arrow: bool [L] (protected left arrow).
    signal_col: i32 [L] (column in the signal-state table, -1 for uncontrolled lanes).
    stop_ctrl: bool [L] (junction lane entered from a stop-sign approach).
    left_nb, right_nb: i32 [L] (same-direction neighbour, -1 none); no_change: bool [L].
    bike: bool [L]; exits: i32 [L, MAX_EXITS] (-1 padded); exit_w: f64 [L, MAX_EXITS] (route weights).
    num_entries: i32 [L]; pred: i32 [L] (the single entry lane, -1 when none or several).
    conflict: i8 [L, L] (CONFLICT_* of lane a against lane b); zin, zout: f64 [L, L] (the arc
      interval of lane a that lane b's vehicles can occupy).
  """
  pts: np.ndarray
  hdg: np.ndarray
  start: np.ndarray
  count: np.ndarray
  ds: np.ndarray
  length: np.ndarray
  lane_type: np.ndarray
  speed_mph: np.ndarray
  v_cap: np.ndarray
  junction: np.ndarray
  junction_id: np.ndarray
  turn: np.ndarray
  prio: np.ndarray
  group: np.ndarray
  arrow: np.ndarray
  signal_col: np.ndarray
  stop_ctrl: np.ndarray
  left_nb: np.ndarray
  right_nb: np.ndarray
  no_change: np.ndarray
  bike: np.ndarray
  exits: np.ndarray
  exit_w: np.ndarray
  num_entries: np.ndarray
  pred: np.ndarray
  conflict: np.ndarray
  zin: np.ndarray
  zout: np.ndarray

  @property
  def num_lanes(self) -> int:
    return int(self.start.shape[0])

  def points(self, l: int) -> np.ndarray:
    return self.pts[self.start[l]:self.start[l] + self.count[l]]


@dataclasses.dataclass(frozen=True)
class Network:
  """A road network in the local frame (lists hold small per-feature arrays; not a hot path).

  Attributes:
    family: str (one of FAMILIES); lanes: LaneTable.
    lines: list of (f64 [n, 2], road-line type); edges: list of (f64 [n, 2], road-edge type).
    crosswalks, speed_bumps, driveways: lists of f64 [4, 2] polygons.
    crosswalk_group: i32 [C] (signal group whose green is the walk phase, -1 unsignalised).
    stop_signs: list of (f64 [2] position, list of controlled lane indices).
    controlled: i32 [S] (signal-controlled lanes in signal-column order).
    sidewalks: list of f64 [n, 2] pedestrian paths; crossings: list of (f64 [n, 2], crosswalk index).
    parking: f64 [K, 3] parking slots (x, y, heading); static_spots: f64 [Q, 3] (x, y, heading).
    sources: i32 [E] lanes where new vehicles enter the scene.
    extent: f64 [4] (xmin, ymin, xmax, ymax) of all lanes.
  """
  family: str
  lanes: LaneTable
  lines: list
  edges: list
  crosswalks: list
  crosswalk_group: np.ndarray
  speed_bumps: list
  driveways: list
  stop_signs: list
  controlled: np.ndarray
  sidewalks: list
  crossings: list
  parking: np.ndarray
  static_spots: np.ndarray
  sources: np.ndarray
  extent: np.ndarray


class _Map:
  """Mutable accumulator used while a family is being built."""

  def __init__(self):
    self.lanes: list[dict] = []
    self.exits: list[list[tuple[int, float]]] = []
    self.left: dict[int, int] = {}
    self.lines, self.edges, self.crosswalks, self.cw_group = [], [], [], []
    self.speed_bumps, self.driveways, self.stop_signs = [], [], []
    self.sidewalks, self.crossings, self.parking, self.static_spots = [], [], [], []
    self.next_junction = 0

  def lane(self, pts, lane_type=LANE_SURFACE, speed_mph=30.0, *, junction=-1, turn=TURN_STRAIGHT, prio=2.0,
           group=-1, arrow=False, stop_ctrl=False, no_change=False, bike=False, spacing=geo.SPACING,
           uniform=False) -> int:
    self.lanes.append(dict(pts=pts if uniform else geo.resample(pts, spacing), lane_type=lane_type, speed_mph=float(speed_mph),
                           junction=junction, turn=turn, prio=prio, group=group, arrow=arrow,
                           stop_ctrl=stop_ctrl, no_change=no_change, bike=bike))
    self.exits.append([])
    return len(self.lanes) - 1

  def link(self, a: int, b: int, weight: float = 1.0):
    self.exits[a].append((b, weight))

  def neighbours(self, lanes_left_to_right):
    for l, r in zip(lanes_left_to_right[:-1], lanes_left_to_right[1:]):
      self.left[r] = l

  def line(self, pts, kind):
    self.lines.append((geo.resample(pts), kind))

  def edge(self, pts, kind=EDGE_BOUNDARY):
    self.edges.append((geo.resample(pts), kind))

  def new_junction(self) -> int:
    self.next_junction += 1
    return self.next_junction - 1


def _slots(curve: np.ndarray, rng, s0: float, s1: float, heading_flip: bool) -> list:
  """Parking slots along a curve between arc lengths s0 and s1 (6.5-8 m apart, some left empty)."""
  cum = geo.arc_length(curve)
  out, s = [], s0 + rng.uniform(0, 4)
  occ = rng.uniform(0.3, 0.95)
  while s < min(s1, cum[-1]):
    if rng.random() < occ:
      x, y = np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])
      i = min(int(np.searchsorted(cum, s)), len(cum) - 1)
      j = max(i - 1, 0)
      i = max(i, j + 1)
      h = math.atan2(curve[i, 1] - curve[j, 1], curve[i, 0] - curve[j, 0]) + (math.pi if heading_flip else 0.0)
      out.append((x, y, h))
    s += rng.uniform(6.5, 8.0)
  return out


def _driveways(m: _Map, edge: np.ndarray, rng, k: int):
  """k driveway polygons just outside an edge (the road is on the edge's left)."""
  if len(edge) < 20:
    return
  for _ in range(k):
    i = int(rng.integers(5, len(edge) - 5))
    t = geo.unit(edge[i + 1] - edge[i - 1])
    out = -geo.rot90(t)
    m.driveways.append(geo.rect(edge[i] + out * 3.0, out, 6.0, rng.uniform(4.0, 6.0)))


def _cross_section_lines(m: _Map, ref, h, n_f, n_b, w, *, bay_b=False, center_kind=LINE_SOLID_DOUBLE_YELLOW,
                         outer_f=False, outer_b=False):
  if h > 0:
    m.line(geo.offset(ref, -h), LINE_SOLID_YELLOW)
    m.line(geo.offset(ref, h), LINE_SOLID_YELLOW)
  else:
    m.line(ref, center_kind)
  for j in range(1, n_f):
    m.line(geo.offset(ref, -(h + w * j)), LINE_BROKEN_WHITE)
  for j in range(1, n_b):
    m.line(geo.offset(ref, h + w * j), LINE_SOLID_WHITE if (bay_b and j == 1) else LINE_BROKEN_WHITE)
  if outer_f:
    m.line(geo.offset(ref, -(h + w * n_f)), LINE_SOLID_WHITE)
  if outer_b:
    m.line(geo.offset(ref, h + w * n_b), LINE_SOLID_WHITE)


def _corridor(m: _Map, rng) -> None:
  length = rng.uniform(170, 300)
  shape = rng.choice(3, p=[0.4, 0.35, 0.25])
  if shape == 0:
    ref = geo.straight((-length / 2, 0.0), (length / 2, 0.0), 0.5)
  elif shape == 1:
    ref = geo.resample(geo.arc_ref(length, rng.uniform(110, 400), rng.choice([-1.0, 1.0])), 0.5)
  else:
    ref = geo.resample(geo.s_curve_ref(length, rng.uniform(6, 18)), 0.5)
  n_f = int(rng.choice([1, 2, 3, 4], p=[0.3, 0.35, 0.25, 0.1]))
  n_b = n_f if rng.random() < 0.8 else int(np.clip(n_f + rng.choice([-1, 1]), 1, 4))
  freeway = min(n_f, n_b) >= 3 and rng.random() < 0.5
  w = rng.uniform(3.6, 3.8) if freeway else rng.uniform(3.3, 3.8)
  raised = freeway or (min(n_f, n_b) >= 2 and rng.random() < 0.25)
  h = rng.uniform(1.5, 4.0) if raised else (rng.uniform(0.3, 1.0) if rng.random() < 0.3 else 0.0)
  bike = (not freeway) and n_f <= 2 and rng.random() < 0.35
  bw = rng.uniform(1.6, 2.0) if bike else 0.0
  park_f = (not freeway) and rng.random() < 0.35
  park_b = (not freeway) and rng.random() < 0.35
  ltype = LANE_FREEWAY if freeway else LANE_SURFACE
  speed = float(rng.choice([55, 60, 65])) if freeway else float(rng.choice([25, 30, 35, 40, 45]))
  n_cut = int(rng.integers(1, 3))
  cuts = np.sort(rng.uniform(0.3, 0.7, n_cut)) if n_cut == 1 else np.sort(rng.uniform(0.2, 0.8, n_cut))
  idx = [0] + [int(c * (len(ref) - 1)) for c in cuts] + [len(ref) - 1]
  segs = list(zip(idx[:-1], idx[1:]))
  # Offsets of the whole reference, then cut: consecutive lane segments share their end points exactly.
  off_f = [geo.offset(ref, -(h + w * (j + 0.5))) for j in range(n_f)]
  off_b = [geo.offset(ref, h + w * (j + 0.5)) for j in range(n_b)]
  off_bf, off_bb = geo.offset(ref, -(h + w * n_f + bw / 2)), geo.offset(ref, h + w * n_b + bw / 2)
  fwd, bwd, bike_f, bike_b = [], [], [], []
  for i0, i1 in segs:
    f = [m.lane(o[i0:i1 + 1], ltype, speed) for o in off_f]
    b = [m.lane(o[i0:i1 + 1][::-1], ltype, speed) for o in off_b]
    m.neighbours(f)
    m.neighbours(b)
    fwd.append(f)
    bwd.append(b)
    if bike:
      bike_f.append(m.lane(off_bf[i0:i1 + 1], LANE_BIKE, speed, bike=True))
      bike_b.append(m.lane(off_bb[i0:i1 + 1][::-1], LANE_BIKE, speed, bike=True))
  for k in range(len(segs) - 1):
    for j in range(n_f):
      m.link(fwd[k][j], fwd[k + 1][j])
    for j in range(n_b):
      m.link(bwd[k + 1][j], bwd[k][j])
    if bike:
      m.link(bike_f[k], bike_f[k + 1])
      m.link(bike_b[k + 1], bike_b[k])
  center = LINE_BROKEN_YELLOW if (n_f == 1 and n_b == 1 and rng.random() < 0.3) else LINE_SOLID_DOUBLE_YELLOW
  if raised:
    m.edge(geo.offset(ref, -h)[::-1], EDGE_MEDIAN)
    m.edge(geo.offset(ref, h), EDGE_MEDIAN)
    for j in range(1, n_f):
      m.line(geo.offset(ref, -(h + w * j)), LINE_BROKEN_WHITE)
    for j in range(1, n_b):
      m.line(geo.offset(ref, h + w * j), LINE_BROKEN_WHITE)
  else:
    _cross_section_lines(m, ref, h, n_f, n_b, w, center_kind=center)
  if bike or park_f:
    m.line(geo.offset(ref, -(h + w * n_f)), LINE_SOLID_WHITE)
  if bike or park_b:
    m.line(geo.offset(ref, h + w * n_b), LINE_SOLID_WHITE)
  wr = h + w * n_f + bw + (PARK_WIDTH if park_f else 0.0)
  wl = h + w * n_b + bw + (PARK_WIDTH if park_b else 0.0)
  right, left = geo.offset(ref, -wr), geo.offset(ref, wl)[::-1]
  m.edge(right)
  m.edge(left)
  if park_f:
    m.parking += _slots(geo.offset(ref, -(wr - PARK_WIDTH / 2)), rng, 3.0, 1e9, False)
  if park_b:
    m.parking += _slots(geo.offset(ref, wl - PARK_WIDTH / 2)[::-1], rng, 3.0, 1e9, False)
  if not freeway:
    m.sidewalks.append(geo.resample(geo.offset(right, -SIDEWALK_OFFSET)))
    m.sidewalks.append(geo.resample(geo.offset(left, -SIDEWALK_OFFSET)))
    for e in (right, left):
      _driveways(m, e, rng, int(rng.integers(0, 3)))
    if rng.random() < 0.6:
      for e in (right, left):
        m.static_spots += [tuple(p) for p in _static_spots(e, rng, int(rng.integers(0, 3)))]
  cum = geo.arc_length(ref)
  if not freeway and rng.random() < 0.25:  # a mid-block crosswalk (unsignalised)
    i = int(np.searchsorted(cum, rng.uniform(0.35, 0.65) * cum[-1]))
    t = geo.unit(ref[i + 1] - ref[i - 1])
    n = geo.rot90(t)
    c = ref[i] + n * (wl - wr) / 2
    m.crosswalks.append(geo.rect(c, n, wl + wr + 1.0, rng.uniform(3.0, 4.0)))
    m.cw_group.append(-1)
    a, b = ref[i] - n * (wr + SIDEWALK_OFFSET), ref[i] + n * (wl + SIDEWALK_OFFSET)
    k = len(m.crosswalks) - 1
    m.crossings.append((_crossing_path(a, b, t), k))
    m.crossings.append((_crossing_path(b, a, -t), k))
  if speed <= 30 and not freeway and rng.random() < 0.25:
    i = int(np.searchsorted(cum, rng.uniform(0.25, 0.75) * cum[-1]))
    t = geo.unit(ref[i + 1] - ref[i - 1])
    n = geo.rot90(t)
    m.speed_bumps.append(geo.rect(ref[i] + n * (wl - wr) / 2, t, 3.5, wl + wr))


def _crossing_path(pa, pb, out_dir) -> np.ndarray:
  """Kerb pa across to kerb pb, then a rounded turn onto the sidewalk along out_dir (0.5 m spacing)."""
  t = geo.unit(pb - pa)
  turn = geo.bezier(pb - t * 1.5, t, pb + out_dir * 1.5, out_dir, 0.39, 24)
  return geo.resample(np.concatenate([geo.straight(pa, pb - t * 1.5)[:-1], turn,
                                      geo.straight(pb + out_dir * 1.5, pb + out_dir * 8.0)[1:]]), 0.5)


def _static_spots(edge: np.ndarray, rng, k: int) -> np.ndarray:
  """Positions for small static objects (bins, poles) beyond the sidewalk of an edge."""
  if k == 0 or len(edge) < 10:
    return np.zeros((0, 3))
  i = rng.integers(2, len(edge) - 2, k)
  t = edge[i + 1] - edge[i - 1]
  out = -geo.rot90(t / np.linalg.norm(t, axis=1, keepdims=True))
  p = edge[i] + out * (SIDEWALK_OFFSET + 3.4)
  return np.concatenate([p, rng.uniform(-np.pi, np.pi, (k, 1))], 1)


@dataclasses.dataclass(frozen=True)
class _Arm:
  """One straight arm of a junction (units: metres, radians, mph).

  Attributes:
    theta: direction out of the junction; u: f64 [2] its unit vector; n: f64 [2] the left normal of u.
    r: the road it belongs to (0 or 1; opposite arms share one); n_in, n_out: lanes towards / away from
    the junction; w: lane width; h: median half-width; park: parking strips; bay: a left-turn bay;
    R: arm length; wl, wr: width left / right of the reference line; speed: limit (mph).
  """
  theta: float
  u: np.ndarray
  n: np.ndarray
  r: int
  n_in: int
  n_out: int
  w: float
  h: float
  park: bool
  bay: bool
  R: float
  wl: float
  wr: float
  speed: float


@dataclasses.dataclass(frozen=True)
class _ArmRoads:
  """What building an arm added to the map: lane indices away from (out) and towards (inn) the junction,
  left to right, and its road edges (f64 [n, 2]; right_edge runs outward, left_edge inward)."""
  out: list
  inn: list
  right_edge: np.ndarray
  left_edge: np.ndarray


def _junction(m: _Map, rng, kind: str) -> None:
  """Signalised 4-way, stop-controlled 4-way or T junction at the origin with straight arms."""
  arms = _junction_arms(rng, kind)
  junction = m.new_junction()
  n_arms = len(arms)
  gaps = np.diff(np.concatenate([[a.theta for a in arms], [arms[0].theta + 2 * np.pi]]))
  wmax = max(max(a.wl, a.wr) for a in arms)
  m_edge = wmax / math.sin(min(float(gaps.min()), math.pi / 2)) + rng.uniform(5.0, 9.0)
  cw = rng.uniform(3.0, 4.0)
  ms = m_edge + 0.5 + cw + 1.0  # the stop line: lanes end / start here
  stop_arms = set(range(n_arms)) if kind == "stop4" else ({1} if kind == "stopT" else set())
  built = [_junction_arm(m, rng, a, kind, m_edge, cw, ms, k in stop_arms) for k, a in enumerate(arms)]
  _junction_corners(m, rng, arms, built)
  _junction_connectors(m, kind, arms, built, stop_arms, m_edge, ms, junction)


def _junction_arms(rng, kind: str) -> list[_Arm]:
  """The arms' directions (jittered by up to 8 degrees) and cross-sections, drawn per road."""
  n_arms = 3 if kind == "stopT" else 4
  ang = np.radians(np.array([0.0, 90.0, 180.0, 270.0])[:n_arms] + rng.uniform(-8, 8, n_arms))
  signal = kind == "signal4"
  if signal:
    roads = [int(rng.choice([1, 2, 3], p=[0.25, 0.5, 0.25])), int(rng.choice([1, 2, 3], p=[0.4, 0.45, 0.15]))]
    speeds = [float(rng.choice([30, 35, 40, 45])), float(rng.choice([25, 30, 35, 40]))]
  else:
    roads = [int(rng.choice([1, 2], p=[0.8, 0.2])), 1]
    speeds = [float(rng.choice([25, 30, 35])), float(rng.choice([25, 30]))]
  widths = rng.uniform(3.2, 3.8, 2)
  bays = [signal and rng.random() < 0.6, signal and rng.random() < 0.4]
  medians = [rng.uniform(0.3, 1.0) if (signal and rng.random() < 0.3) else 0.0 for _ in range(2)]
  arms = []
  for k in range(n_arms):
    r = k % 2
    park = roads[r] <= 2 and rng.random() < 0.3
    n_out, n_in = roads[r], roads[r] + int(bays[r])
    h, w = medians[r], widths[r]
    arms.append(_Arm(theta=ang[k], u=geo.dir_of(ang[k]), n=geo.rot90(geo.dir_of(ang[k])), r=r, n_in=n_in,
                     n_out=n_out, w=w, h=h, park=park, bay=bays[r], R=rng.uniform(75, 140),
                     wl=h + n_in * w + (PARK_WIDTH if park else 0.0),
                     wr=h + n_out * w + (PARK_WIDTH if park else 0.0), speed=speeds[r]))
  return arms


def _junction_arm(m: _Map, rng, a: _Arm, kind: str, m_edge: float, cw: float, ms: float, stop: bool) -> _ArmRoads:
  """An arm's lanes (from the stop line out), markings, parking, crosswalk and stop sign."""
  u, n, w, h = a.u, a.n, a.w, a.h
  p0, p1 = u * ms, u * a.R
  out = [m.lane(geo.straight(p0 - n * (h + w * (j + 0.5)), p1 - n * (h + w * (j + 0.5))), LANE_SURFACE,
                a.speed, uniform=True) for j in range(a.n_out)]
  inn = [m.lane(geo.straight(p1 + n * (h + w * (j + 0.5)), p0 + n * (h + w * (j + 0.5))), LANE_SURFACE,
                a.speed, no_change=(a.bay and j == 0), uniform=True) for j in range(a.n_in)]
  m.neighbours(out)
  m.neighbours(inn)
  ref = geo.straight(p0, p1)
  center = LINE_BROKEN_YELLOW if (kind != "signal4" and rng.random() < 0.3) else LINE_SOLID_DOUBLE_YELLOW
  _cross_section_lines(m, ref, h, a.n_out, a.n_in, w, bay_b=a.bay, center_kind=center,
                       outer_f=a.park, outer_b=a.park)
  right_edge = geo.straight(u * m_edge - n * a.wr, p1 - n * a.wr)
  left_edge = geo.straight(p1 + n * a.wl, u * m_edge + n * a.wl)
  if a.park:
    m.parking += _slots(geo.straight(u * (ms + 6) - n * (a.wr - 1.2), p1 - n * (a.wr - 1.2)), rng, 0, 1e9,
                        False)
    m.parking += _slots(geo.straight(p1 + n * (a.wl - 1.2), u * (ms + 6) + n * (a.wl - 1.2)), rng, 0, 1e9,
                        False)
  # Crosswalk across the arm, between the corner and the stop line.
  dc = m_edge + 0.5 + cw / 2
  m.crosswalks.append(geo.rect(u * dc + n * (a.wl - a.wr) / 2, n, a.wl + a.wr + 1.0, cw))
  m.cw_group.append((1 - a.r) if kind == "signal4" else -1)
  ci = len(m.crosswalks) - 1
  pa, pb = u * dc - n * (a.wr + SIDEWALK_OFFSET), u * dc + n * (a.wl + SIDEWALK_OFFSET)
  m.crossings.append((_crossing_path(pa, pb, u), ci))
  m.crossings.append((_crossing_path(pb, pa, u), ci))
  if stop:
    m.stop_signs.append((u * (ms + 0.5) + n * (a.wl + 1.0), list(inn)))
  return _ArmRoads(out=out, inn=inn, right_edge=right_edge, left_edge=left_edge)


def _junction_corners(m: _Map, rng, arms: list[_Arm], built: list[_ArmRoads]) -> None:
  """Corners: arm k's left edge inward, a fillet, arm k+1's right edge outward (road on the left)."""
  n_arms = len(arms)
  for k in range(n_arms):
    a, b = arms[k], arms[(k + 1) % n_arms]
    ea, eb = built[k], built[(k + 1) % n_arms]
    fa, fb = ea.left_edge[-1], eb.right_edge[0]
    fillet = geo.bezier(fa, -a.u, fb, b.u, 0.39)
    piece = geo.resample(np.concatenate([ea.left_edge[:-1], fillet, eb.right_edge[1:]]))
    m.edge(piece)
    m.sidewalks.append(geo.resample(geo.offset(piece, -SIDEWALK_OFFSET)))
    if rng.random() < 0.5:
      m.static_spots += [tuple(p) for p in _static_spots(piece, rng, int(rng.integers(1, 3)))]
    _driveways(m, ea.left_edge, rng, int(rng.random() < 0.3))


def _junction_connectors(m: _Map, kind: str, arms: list[_Arm], built: list[_ArmRoads], stop_arms: set,
                         m_edge: float, ms: float, junction: int) -> None:
  """Connector lanes through the junction from every arm to every other one, linked to the arm lanes."""
  signal = kind == "signal4"
  for k, (a, ea) in enumerate(zip(arms, built)):
    for j, (b, eb) in enumerate(zip(arms, built)):
      if j == k:
        continue
      turn = _turn_between(a, b)
      pairs, weight = _connector_pairs(a, ea, eb, turn)
      stop = k in stop_arms
      prio = _connector_prio(kind, stop, turn)
      for li, lo in pairs:
        pts = _connector_path(m.lanes[li]["pts"], m.lanes[lo]["pts"], a, b, turn, m_edge, ms)
        c = m.lane(pts, LANE_SURFACE, min(a.speed, b.speed), junction=junction, turn=turn, prio=prio,
                   group=(a.r if signal else -1), arrow=(signal and a.bay and turn == TURN_LEFT),
                   stop_ctrl=stop)
        m.link(li, c, weight if not (a.bay and li == ea.inn[0]) else 1.0)
        m.link(c, lo)


def _turn_between(a: _Arm, b: _Arm) -> int:
  """TURN_* of a drive in on arm a and out on arm b (straight within 35 degrees)."""
  delta = (b.theta - a.theta - math.pi + math.pi) % (2 * math.pi) - math.pi
  return TURN_STRAIGHT if abs(delta) < math.radians(35) else (TURN_LEFT if delta > 0 else TURN_RIGHT)


def _connector_pairs(a: _Arm, ea: _ArmRoads, eb: _ArmRoads, turn: int):
  """([(in lane, out lane)], route weight): through lanes pair up from the right (bays go straight on
  only when no other lane does), lefts from the leftmost lane, rights from the rightmost."""
  if turn == TURN_STRAIGHT:
    through_in = ea.inn[int(a.bay):]
    return [(through_in[-1 - r], eb.out[-1 - r] if r < len(eb.out) else eb.out[0])
            for r in range(len(through_in))], 0.6
  if turn == TURN_LEFT:
    return [(ea.inn[0], eb.out[0])], 0.2
  return [(ea.inn[-1], eb.out[-1])], 0.2


def _connector_prio(kind: str, stop: bool, turn: int) -> float:
  """Right of way of a connector (higher wins): the stop-controlled approach yields, lefts yield to the rest."""
  if kind == "stopT":
    return 1.0 if stop else (1.5 if turn == TURN_LEFT else 2.0)
  if kind == "stop4":
    return 1.0
  return 1.0 if turn == TURN_LEFT else 2.0


def _connector_path(pin, pout, a: _Arm, b: _Arm, turn: int, m_edge: float, ms: float) -> np.ndarray:
  """Straight across the crosswalk, a curve between the corner mouths, straight to the lane."""
  kk = 0.39 if turn != TURN_STRAIGHT else 0.33
  pa = pin[-1] - a.u * (ms - m_edge)
  pb = pout[0] - b.u * (ms - m_edge)
  return np.concatenate([geo.straight(pin[-1], pa)[:-1], geo.bezier(pa, -a.u, pb, b.u, kk),
                         geo.straight(pb, pout[0])[1:]])


def _merge(m: _Map, rng) -> None:
  """A straight road with an on-ramp merging into its right-most forward lane."""
  length = rng.uniform(220, 300)
  freeway = rng.random() < 0.7
  n_f, n_b = int(rng.choice([2, 3, 4], p=[0.4, 0.4, 0.2])), int(rng.choice([2, 3], p=[0.6, 0.4]))
  w = rng.uniform(3.6, 3.8) if freeway else rng.uniform(3.4, 3.7)
  h = rng.uniform(1.5, 3.0) if freeway else rng.uniform(0.0, 0.8)
  ltype = LANE_FREEWAY if freeway else LANE_SURFACE
  speed = float(rng.choice([55, 60, 65])) if freeway else float(rng.choice([40, 45]))
  ramp_speed = float(rng.choice([35, 40, 45])) if freeway else 35.0
  x_m = rng.uniform(-30, 50)
  ref = geo.straight((-length / 2, 0.0), (length / 2, 0.0), 0.5)
  y_r = -(h + w * (n_f - 0.5))
  lr, dy = rng.uniform(110, 150), rng.uniform(20, 32)
  ang0 = math.radians(rng.uniform(15, 22))
  ramp = geo.resample(geo.bezier((x_m - lr, y_r - dy), geo.dir_of(ang0), (x_m, y_r), (1.0, 0.0), 0.4, 200), 0.5)
  # The merge zone starts where the ramp is still a lane width and a metre clear of the main lane.
  cut = int(np.nonzero(ramp[:, 1] <= y_r - (w + 1.0))[0][-1])
  xs = [-length / 2, float(ramp[cut, 0]), x_m, length / 2]
  junction = m.new_junction()
  fwd = []
  for k in range(3):
    f = []
    for j in range(n_f):
      y = -(h + w * (j + 0.5))
      jn = junction if (k == 1 and j == n_f - 1) else -1
      f.append(m.lane(geo.straight((xs[k], y), (xs[k + 1], y)), ltype, speed, junction=jn, prio=2.0,
                      no_change=jn >= 0))
    m.neighbours(f)
    fwd.append(f)
  for k in range(2):
    for j in range(n_f):
      m.link(fwd[k][j], fwd[k + 1][j])
  bwd = [m.lane(geo.straight((length / 2, h + w * (j + 0.5)), (-length / 2, h + w * (j + 0.5))), ltype, speed)
         for j in range(n_b)]
  m.neighbours(bwd)
  wr, wl = h + w * n_f, h + w * n_b
  r_up = m.lane(ramp[:cut + 1], ltype, ramp_speed)
  r_mg = m.lane(ramp[cut:], ltype, ramp_speed, junction=junction, prio=1.0, no_change=True)
  m.link(r_up, r_mg)
  m.link(r_mg, fwd[2][n_f - 1])
  if h > 1.2:
    m.edge(geo.offset(ref, -h)[::-1], EDGE_MEDIAN)
    m.edge(geo.offset(ref, h), EDGE_MEDIAN)
    for j in range(1, n_f):
      m.line(geo.offset(ref, -(h + w * j)), LINE_BROKEN_WHITE)
    for j in range(1, n_b):
      m.line(geo.offset(ref, h + w * j), LINE_BROKEN_WHITE)
  else:
    _cross_section_lines(m, ref, h, n_f, n_b, w)
  left_e, right_e = geo.offset(ramp, w / 2), geo.offset(ramp, -w / 2)
  g = int(np.argmax(left_e[:, 1] >= -wr))
  # The gore: along the main edge to the tip, then back up the ramp's left edge (the tip vertex is kept).
  tip = np.array([left_e[g, 0], -wr])
  back = geo.resample(np.concatenate([tip[None], left_e[g - 1::-1]]))
  piece1 = np.concatenate([geo.straight((-length / 2, -wr), tip), back[1:]])
  piece2 = np.concatenate([right_e, geo.straight((x_m, -wr), (length / 2, -wr))[1:]])
  m.edges.append((piece1, EDGE_BOUNDARY))
  m.edge(piece2)
  m.edge(geo.straight((length / 2, wl), (-length / 2, wl)))
  if not freeway:
    m.sidewalks.append(geo.resample(geo.offset(geo.straight((length / 2, wl), (-length / 2, wl)), -SIDEWALK_OFFSET)))


def _lane_table(m: _Map, controlled: list[int]) -> LaneTable:
  L = len(m.lanes)
  pts = [ln["pts"] for ln in m.lanes]
  count = np.array([len(p) for p in pts], np.int64)
  start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
  length = np.array([geo.arc_length(p)[-1] for p in pts])
  hdg = [geo.headings(p) for p in pts]
  v_cap = np.empty(L)
  for l, hh in enumerate(hdg):
    kappa = np.abs(np.diff(hh)) / max(length[l] / (count[l] - 1), 1e-6)
    v_cap[l] = min(40.0, math.sqrt(A_LAT / max(float(kappa.max(initial=0.0)), 1e-4)))
  exits = -np.ones((L, MAX_EXITS), np.int32)
  exit_w = np.zeros((L, MAX_EXITS))
  n_entries = np.zeros(L, np.int32)
  pred = -np.ones(L, np.int32)
  for a, ex in enumerate(m.exits):
    for k, (b, wgt) in enumerate(ex[:MAX_EXITS]):
      exits[a, k] = b
      exit_w[a, k] = wgt
      n_entries[b] += 1
      pred[b] = a
  pred[n_entries != 1] = -1
  left_nb = -np.ones(L, np.int32)
  right_nb = -np.ones(L, np.int32)
  for r, l in m.left.items():
    left_nb[r] = l
    right_nb[l] = r
  col = -np.ones(L, np.int32)
  col[np.asarray(controlled, np.int64)] = np.arange(len(controlled), dtype=np.int32)
  get = lambda k, dt: np.array([ln[k] for ln in m.lanes], dt)
  junction_id = get("junction", np.int32)
  conflict, zin, zout = _conflicts(pts, length, junction_id, exits)
  return LaneTable(pts=np.concatenate(pts), hdg=np.concatenate(hdg), start=start, count=count,
                   ds=length / (count - 1), length=length, lane_type=get("lane_type", np.int32),
                   speed_mph=get("speed_mph", np.float64), v_cap=v_cap, junction=junction_id >= 0,
                   junction_id=junction_id, turn=get("turn", np.int32), prio=get("prio", np.float64),
                   group=get("group", np.int32), arrow=get("arrow", bool), signal_col=col,
                   stop_ctrl=get("stop_ctrl", bool), left_nb=left_nb, right_nb=right_nb,
                   no_change=get("no_change", bool), bike=get("bike", bool), exits=exits, exit_w=exit_w,
                   num_entries=n_entries, pred=pred, conflict=conflict, zin=zin, zout=zout)


def _conflicts(pts, length, junction_id, exits, close: float = 2.6, margin: float = 2.0):
  """Pairwise conflict zones between lanes of the same junction (geometry at 2 m resolution)."""
  L = len(pts)
  conflict = np.zeros((L, L), np.int8)
  zin = np.zeros((L, L))
  zout = np.zeros((L, L))
  entries = [set() for _ in range(L)]
  for a in range(L):
    for b in exits[a]:
      if b >= 0:
        entries[b].add(a)
  for jid in np.unique(junction_id[junction_id >= 0]):
    lanes = np.nonzero(junction_id == jid)[0]
    J = len(lanes)
    sub = [pts[l][::2] for l in lanes]
    P = max(len(p) for p in sub)
    xy = np.full((J, P, 2), 1e6)
    arc = np.zeros((J, P))
    for i, (l, p) in enumerate(zip(lanes, sub)):
      xy[i, :len(p)] = p
      arc[i, :len(p)] = geo.linspace(0.0, length[l], len(pts[l]))[::2]
    flat = xy.reshape(-1, 2).astype(np.float32)
    d2 = (flat[:, None, 0] - flat[None, :, 0]) ** 2 + (flat[:, None, 1] - flat[None, :, 1]) ** 2
    near = (d2.reshape(J, P, J, P) < close * close).any(3)  # [J(a), P(a), J(b)]
    has = near.any(1)  # [J, J]
    first = np.argmax(near, axis=1)
    last = P - 1 - np.argmax(near[:, ::-1, :], axis=1)
    inc = np.zeros((J, L), bool)  # entry lanes of each junction lane
    for i, l in enumerate(lanes):
      inc[i, list(entries[l])] = True
    shared = (inc.astype(np.int32) @ inc.T.astype(np.int32)) > 0
    ex = np.zeros((J, J), bool)
    for i, a in enumerate(lanes):
      ex[i] = np.isin(lanes, exits[a])
    has &= ~np.eye(J, dtype=bool) & ~ex & ~ex.T
    ia, ib = np.nonzero(has)
    A, B = lanes[ia], lanes[ib]
    div = shared[ia, ib]
    conflict[A, B] = np.where(div, CONFLICT_DIVERGE, CONFLICT_CROSS)
    zin[A, B] = np.where(div, 0.0, np.maximum(arc[ia, first[ia, ib]] - margin, 0.0))
    zout[A, B] = np.minimum(arc[ia, last[ia, ib]] + margin, length[A])
  return conflict, zin, zout


def build_network(rng: np.random.Generator, family: str | None = None) -> Network:
  """A random road network of one family (drawn with FAMILY_P unless given)."""
  if family is None:
    family = FAMILIES[int(rng.choice(len(FAMILIES), p=FAMILY_P))]
  m = _Map()
  if family == "corridor":
    _corridor(m, rng)
  elif family in ("signal4", "stop4", "stopT"):
    _junction(m, rng, family)
  elif family == "merge":
    _merge(m, rng)
  else:
    raise ValueError(f"unknown road family {family!r}")
  controlled = [l for l, ln in enumerate(m.lanes) if ln["group"] >= 0]
  lanes = _lane_table(m, controlled)
  sources = np.nonzero((lanes.num_entries == 0) & ~lanes.junction & ~lanes.bike)[0].astype(np.int32)
  allp = lanes.pts
  extent = np.array([allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max()])
  return Network(family=family, lanes=lanes, lines=m.lines, edges=m.edges, crosswalks=m.crosswalks,
                 crosswalk_group=np.asarray(m.cw_group, np.int32), speed_bumps=m.speed_bumps,
                 driveways=m.driveways, stop_signs=m.stop_signs, controlled=np.asarray(controlled, np.int32),
                 sidewalks=m.sidewalks, crossings=m.crossings,
                 parking=np.asarray(m.parking, np.float64).reshape(-1, 3),
                 static_spots=np.asarray(m.static_spots, np.float64).reshape(-1, 3), sources=sources, extent=extent)
