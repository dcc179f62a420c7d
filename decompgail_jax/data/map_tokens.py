"""Map polylines -> 3-point map-token pieces (smart_catk.md 2.2-2.4), numpy, offline.

A piece is 3 points about 2.5 m apart: points 0, 5 and 10 of an 11-point window of a polyline
resampled every 0.5 m (a 5 m stretch). Each piece carries its first point's heading, a point
type 0-9, a polygon type 0-3 and a light type 0-4 (the signal at the current step).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from decompgail_jax.data import scenario as scn

# Polygon types (map_pl_type).
PL_LANE, PL_ROAD_EDGE, PL_ROAD_LINE, PL_CROSSWALK = 0, 1, 2, 3
# Point types (map_type): lanes 0-3, road edges 3-5 (proto type + 3), road lines 6-8, polygons 9.
PT_FREEWAY, PT_SURFACE, PT_STOP_SIGN_LANE, PT_BIKE = 0, 1, 2, 3
PT_BROKEN, PT_SOLID_SINGLE, PT_DOUBLE, PT_POLYGON = 6, 7, 8, 9
# Light types (map_light).
LIGHT_NONE, LIGHT_UNKNOWN, LIGHT_STOP, LIGHT_GO, LIGHT_CAUTION = 0, 1, 2, 3, 4
# Road-line proto types: BROKEN_SINGLE_WHITE 1, BROKEN_SINGLE_YELLOW 4, BROKEN_DOUBLE_YELLOW 5 are
# broken; SOLID_SINGLE_WHITE 2, SOLID_SINGLE_YELLOW 6 solid single; the rest (UNKNOWN 0,
# SOLID_DOUBLE_WHITE 3, SOLID_DOUBLE_YELLOW 7, PASSING_DOUBLE_YELLOW 8) double.
_ROAD_LINE_POINT_TYPE = {1: PT_BROKEN, 4: PT_BROKEN, 5: PT_BROKEN, 2: PT_SOLID_SINGLE, 6: PT_SOLID_SINGLE}
WINDOW, STRIDE, MIN_PIECE_POINTS = 11, 10, 3
DUMMY_XY = 6e4  # the single piece of an empty map (float16-safe, far from everything)


def light_from_state_name(name: str) -> int:
  """Light type of a TrafficSignalLaneState name, by substring (ARROW_STOP -> STOP, ...)."""
  for key, light in (("STOP", LIGHT_STOP), ("GO", LIGHT_GO), ("CAUTION", LIGHT_CAUTION)):
    if key in name:
      return light
  return LIGHT_UNKNOWN


def _light_table() -> np.ndarray:
  from waymo_open_dataset.protos import map_pb2

  enum = map_pb2.TrafficSignalLaneState.State
  table = np.full(max(enum.values()) + 1, LIGHT_UNKNOWN, np.int32)
  for name, value in enum.items():
    table[value] = light_from_state_name(name)
  return table


_LIGHT_OF_STATE = None


def light_of_state(state: np.ndarray) -> np.ndarray:
  """int32 light types (1-4) of TrafficSignalLaneState.State values (an unknown value -> UNKNOWN)."""
  global _LIGHT_OF_STATE
  if _LIGHT_OF_STATE is None:
    _LIGHT_OF_STATE = _light_table()
  state = np.asarray(state, np.int64)
  ok = (state >= 0) & (state < len(_LIGHT_OF_STATE))
  return np.where(ok, _LIGHT_OF_STATE[np.clip(state, 0, len(_LIGHT_OF_STATE) - 1)], LIGHT_UNKNOWN).astype(np.int32)


def _resample(run: np.ndarray, step: float) -> np.ndarray:
  """Points every `step` metres of arc length from the start, plus the exact end: [N, 2]."""
  seg = np.linalg.norm(np.diff(run, axis=0), axis=-1)
  keep = np.concatenate([[True], seg > 0])  # drop repeated points so the arc length is increasing
  run, seg = run[keep], seg[keep[1:]]
  cum = np.concatenate([[0.0], np.cumsum(seg)])
  s = np.concatenate([np.arange(0.0, cum[-1], step), cum[-1:]]) if cum[-1] > 0 else cum[-1:]
  return np.stack([np.interp(s, cum, run[:, 0]), np.interp(s, cum, run[:, 1])], -1)


def _headings(pts: np.ndarray) -> np.ndarray:
  """[N] heading of each point towards the next; the last copies the previous (0 for one point)."""
  if len(pts) < 2:
    return np.zeros(len(pts))
  d = np.diff(pts, axis=0)
  h = np.arctan2(d[:, 1], d[:, 0])
  return np.concatenate([h, h[-1:]])


def _even3(n: int) -> np.ndarray:
  """3 evenly spaced indices into n points (floored, as torch's linspace(...).long())."""
  return np.linspace(0, n - 1, 3).astype(np.int64)


def split_polyline(xy: np.ndarray, gap_m: float = 3.0, step_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
  """Cuts one polyline into 3-point pieces (smart_catk.md 2.4 steps 2-7).

  Args:
    xy: float [P, 2] points (the caller has already dropped the final vertex and skipped P <= 2).
  Returns:
    pos float64 [K, 3, 2] and theta float64 [K] (heading of each piece's first point). Breaks at
    gaps > gap_m; each run of >= 2 points is resampled every step_m plus its exact end (N points),
    cut into windows of 11 points with stride 10 keeping points 0/5/10; a leftover of >= 3 points
    after the last window adds a tail piece (3 evenly spaced indices of the points from the last
    window's end on); a run of 3 <= N < 11 points is one piece.
  """
  xy = np.asarray(xy, np.float64).reshape(-1, 2)
  pos, theta = [], []
  if len(xy) >= 2:
    gaps = np.linalg.norm(np.diff(xy, axis=0), axis=-1) > gap_m
    bounds = np.concatenate([[0], np.nonzero(gaps)[0] + 1, [len(xy)]])
    for a, b in zip(bounds[:-1], bounds[1:]):
      if b - a < 2:
        continue
      pts = _resample(xy[a:b], step_m)
      head = _headings(pts)
      n = len(pts)
      if n >= WINDOW:
        k = (n - WINDOW) // STRIDE + 1
        starts = np.arange(k) * STRIDE
        idx = starts[:, None] + np.array([0, 5, 10])[None]
        pos.append(pts[idx]); theta.append(head[starts])
        if (n - WINDOW) % STRIDE >= MIN_PIECE_POINTS:
          s = k * STRIDE
          idx = s + _even3(n - s)
          pos.append(pts[idx][None]); theta.append(head[s:s + 1])
      elif n >= MIN_PIECE_POINTS:
        pos.append(pts[_even3(n)][None]); theta.append(head[:1])
  if not pos:
    return np.zeros((0, 3, 2)), np.zeros(0)
  return np.concatenate(pos, 0), np.concatenate(theta, 0)


def polygon_outline(xy: np.ndarray, step_m: float = 1.0) -> np.ndarray:
  """The polyline CAT-K walks for a crosswalk / speed bump / driveway polygon (smart_catk.md 2.2).

  Takes vertices floor(0, n/4, n/2, 3n/4), picks the longer pair of opposite edges, densifies each
  every `step_m` (keeping its exact end) and returns [edge A, A reversed, edge B, B reversed]: [Q, 2].
  """
  xy = np.asarray(xy, np.float64).reshape(-1, 2)
  n = len(xy)
  if n == 0:
    return xy
  v = xy[(np.arange(4) * n) // 4]
  if np.linalg.norm(v[1] - v[0]) > np.linalg.norm(v[2] - v[1]):
    edges = ((v[0], v[1]), (v[2], v[3]))
  else:
    edges = ((v[0], v[3]), (v[2], v[1]))
  out = []
  for s, e in edges:
    length = np.linalg.norm(e - s)
    d = np.arange(0.0, length, step_m)
    pts = np.concatenate([s + (e - s) * (d / length)[:, None], e[None]]) if length > 0 else np.stack([s, e])
    out += [pts, pts[::-1]]
  return np.concatenate(out, 0)


@dataclasses.dataclass(frozen=True)
class MapPieces:
  """All map-token pieces of a scene, before padding (K pieces).

  pos float64 [K, 3, 2]; theta float64 [K]; point_type, pl_type, light int32 [K].
  """
  pos: np.ndarray
  theta: np.ndarray
  point_type: np.ndarray
  pl_type: np.ndarray
  light: np.ndarray

  @property
  def num_pieces(self) -> int:
    return int(self.theta.shape[0])


def _current_lights(sc: scn.Scenario) -> dict[int, int]:
  """lane id -> light type (1-4) from the signal states at the current step."""
  dms = sc.dynamic_map_states
  t = sc.current_time_index
  if t >= dms.num_steps or dms.lane_id.size == 0:
    return {}
  present = dms.present[t]
  lights = light_of_state(dms.state[t])
  return {int(l): int(g) for l, g, p in zip(dms.lane_id, lights, present) if p}


def scenario_pieces(sc: scn.Scenario, gap_m: float = 3.0, step_m: float = 0.5,
                    polygon_step_m: float = 1.0) -> MapPieces:
  """Every map-token piece of a scenario: lanes, road edges, road lines, then crosswalks, speed bumps
  and driveways, each kind in proto order (an empty map gives one dummy piece at (6e4, 6e4))."""
  stop_lanes = set(int(x) for x in sc.stop_signs.lanes[:, 1])
  lights = _current_lights(sc)
  pos, theta, pt, pl, li = [], [], [], [], []

  def add(xy, point_type, pl_type, light):
    xy = xy[:-1]  # CAT-K drops the final vertex of every polyline
    if len(xy) <= 2:
      return
    p, t = split_polyline(xy, gap_m, step_m)
    pos.append(p); theta.append(t)
    for lst, v in ((pt, point_type), (pl, pl_type), (li, light)):
      lst.append(np.full(len(t), v, np.int32))

  lanes = sc.lanes
  for f in range(lanes.num_features):
    ltype, fid = int(lanes.feature_type[f]), int(lanes.feature_id[f])
    if ltype == scn.LANE_BIKE:
      ptype = PT_BIKE
    elif fid in stop_lanes:
      ptype = PT_STOP_SIGN_LANE
    else:
      ptype = PT_FREEWAY if ltype == scn.LANE_FREEWAY else PT_SURFACE
    add(lanes.points(f)[:, :2], ptype, PL_LANE, lights.get(fid, LIGHT_NONE))
  for f in range(sc.road_edges.num_features):
    add(sc.road_edges.points(f)[:, :2], int(sc.road_edges.feature_type[f]) + 3, PL_ROAD_EDGE, LIGHT_NONE)
  for f in range(sc.road_lines.num_features):
    ptype = _ROAD_LINE_POINT_TYPE.get(int(sc.road_lines.feature_type[f]), PT_DOUBLE)
    add(sc.road_lines.points(f)[:, :2], ptype, PL_ROAD_LINE, LIGHT_NONE)
  for polys in (sc.crosswalks, sc.speed_bumps, sc.driveways):
    for f in range(polys.num_features):
      add(polygon_outline(polys.points(f)[:, :2], polygon_step_m), PT_POLYGON, PL_CROSSWALK, LIGHT_NONE)

  if not pos or sum(len(t) for t in theta) == 0:
    return MapPieces(pos=np.full((1, 3, 2), DUMMY_XY), theta=np.zeros(1), point_type=np.zeros(1, np.int32),
                     pl_type=np.zeros(1, np.int32), light=np.zeros(1, np.int32))
  return MapPieces(pos=np.concatenate(pos), theta=np.concatenate(theta), point_type=np.concatenate(pt),
                   pl_type=np.concatenate(pl), light=np.concatenate(li))


def select_nearest(pieces: MapPieces, center_xy: np.ndarray, max_tokens: int) -> np.ndarray:
  """Indices of the pieces to keep: all if they fit, else the `max_tokens` whose first point is
  nearest to `center_xy` (ties by index), returned in their original order: int64 [<= max_tokens]."""
  k = pieces.num_pieces
  if k <= max_tokens:
    return np.arange(k)
  d = np.linalg.norm(pieces.pos[:, 0] - np.asarray(center_xy, np.float64)[None], axis=-1)
  return np.sort(np.argsort(d, kind="stable")[:max_tokens])
