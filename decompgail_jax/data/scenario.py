"""WOMD `scenario_pb2.Scenario` -> typed, fixed-shape numpy pytrees.

Shapes: A tracks, T steps (91 for training/validation, 11 for the testing split), L signal
lanes per step, P_k points of map-feature kind k. Map polylines of one kind are stored
flat (all points concatenated) with a per-point feature index, so every array has a fixed
shape and no Python lists survive parsing. Invalid track steps hold the values of the proto
(WOMD stores zeros there).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from decompgail_jax.errors import ScenarioError

# Track.ObjectType
TYPE_UNSET, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = 0, 1, 2, 3, 4
TYPE_NAMES = {0: "unset", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
# LaneCenter.LaneType
LANE_UNDEFINED, LANE_FREEWAY, LANE_SURFACE_STREET, LANE_BIKE = 0, 1, 2, 3
# TrafficSignalLaneState.State
SIGNAL_UNKNOWN, SIGNAL_ARROW_STOP, SIGNAL_ARROW_CAUTION, SIGNAL_ARROW_GO = 0, 1, 2, 3
SIGNAL_STOP, SIGNAL_CAUTION, SIGNAL_GO, SIGNAL_FLASHING_STOP, SIGNAL_FLASHING_CAUTION = 4, 5, 6, 7, 8
MAP_KINDS = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump", "driveway")


@dataclasses.dataclass(frozen=True)
class Tracks:
  """All tracks of a scenario, in proto order.

  Attributes (A tracks, T steps):
    x, y, z, heading, vx, vy, length, width, height: float64 [A, T] (proto doubles/floats).
    valid: bool [A, T].
    object_type: int32 [A] (UNSET 0, VEHICLE 1, PEDESTRIAN 2, CYCLIST 3, OTHER 4).
    object_id: int64 [A].
    is_sdc, is_object_of_interest, is_track_to_predict: bool [A] (the role bits).
    predict_difficulty: int32 [A] (tracks_to_predict difficulty, 0 where not predicted).
  """
  x: np.ndarray
  y: np.ndarray
  z: np.ndarray
  heading: np.ndarray
  vx: np.ndarray
  vy: np.ndarray
  length: np.ndarray
  width: np.ndarray
  height: np.ndarray
  valid: np.ndarray
  object_type: np.ndarray
  object_id: np.ndarray
  is_sdc: np.ndarray
  is_object_of_interest: np.ndarray
  is_track_to_predict: np.ndarray
  predict_difficulty: np.ndarray

  @property
  def num_tracks(self) -> int:
    return int(self.x.shape[0])


@dataclasses.dataclass(frozen=True)
class Polylines:
  """Map features of one kind, with their points concatenated.

  Attributes (F features, P points in all):
    feature_id: int64 [F] (MapFeature.id).
    feature_type: int32 [F] (lane / road-line / road-edge type; 0 for polygons and stop signs).
    speed_limit_mph: float32 [F] (lanes; 0 elsewhere).
    start: int64 [F], count: int64 [F]: the points of feature f are xyz[start[f]:start[f]+count[f]].
    xyz: float64 [P, 3].
    point_feature: int32 [P] (the feature index of every point).
  """
  feature_id: np.ndarray
  feature_type: np.ndarray
  speed_limit_mph: np.ndarray
  start: np.ndarray
  count: np.ndarray
  xyz: np.ndarray
  point_feature: np.ndarray

  @property
  def num_features(self) -> int:
    return int(self.feature_id.shape[0])

  @property
  def num_points(self) -> int:
    return int(self.xyz.shape[0])

  def points(self, f: int) -> np.ndarray:
    return self.xyz[self.start[f]:self.start[f] + self.count[f]]


@dataclasses.dataclass(frozen=True)
class LaneGraph:
  """Lane connectivity as (lane feature id, other feature id) pairs: int64 [E, 2] each."""
  entry: np.ndarray
  exit: np.ndarray
  left_neighbor: np.ndarray
  right_neighbor: np.ndarray


@dataclasses.dataclass(frozen=True)
class StopSigns:
  """Stop signs: feature_id int64 [S], position float64 [S, 3], controlled lanes int64 [E, 2] (sign index, lane id)."""
  feature_id: np.ndarray
  position: np.ndarray
  lanes: np.ndarray


@dataclasses.dataclass(frozen=True)
class DynamicMapStates:
  """Traffic-signal states per step, over the union of signalised lanes.

  Attributes (T_d dynamic steps, L signalised lanes):
    lane_id: int64 [L] (sorted).
    state: int32 [T_d, L] (TrafficSignalLaneState.State; 0 UNKNOWN where a lane is absent at a step).
    present: bool [T_d, L].
    stop_point: float64 [T_d, L, 3] (zeros where absent).
  """
  lane_id: np.ndarray
  state: np.ndarray
  present: np.ndarray
  stop_point: np.ndarray

  @property
  def num_steps(self) -> int:
    return int(self.state.shape[0])


@dataclasses.dataclass(frozen=True)
class Scenario:
  """One WOMD scenario as numpy arrays."""
  scenario_id: str
  timestamps_seconds: np.ndarray  # float64 [T]
  current_time_index: int
  sdc_track_index: int
  tracks: Tracks
  lanes: Polylines
  lane_graph: LaneGraph
  road_lines: Polylines
  road_edges: Polylines
  crosswalks: Polylines
  speed_bumps: Polylines
  driveways: Polylines
  stop_signs: StopSigns
  dynamic_map_states: DynamicMapStates

  @property
  def num_steps(self) -> int:
    return int(self.tracks.x.shape[1]) if self.tracks.num_tracks else int(self.timestamps_seconds.shape[0])

  @property
  def sim_agent_mask(self) -> np.ndarray:
    """bool [A]: tracks valid at the current step (the WOSAC sim agents)."""
    return self.tracks.valid[:, self.current_time_index]

  @property
  def evaluated_mask(self) -> np.ndarray:
    """bool [A]: the SDC plus tracks_to_predict (the WOSAC evaluated agents)."""
    m = self.tracks.is_track_to_predict.copy()
    m[self.sdc_track_index] = True
    return m

  def map_feature_counts(self) -> dict[str, int]:
    return {"lane": self.lanes.num_features, "road_line": self.road_lines.num_features,
            "road_edge": self.road_edges.num_features, "stop_sign": int(self.stop_signs.feature_id.shape[0]),
            "crosswalk": self.crosswalks.num_features, "speed_bump": self.speed_bumps.num_features,
            "driveway": self.driveways.num_features}

  def num_map_points(self) -> int:
    return (self.lanes.num_points + self.road_lines.num_points + self.road_edges.num_points
            + self.crosswalks.num_points + self.speed_bumps.num_points + self.driveways.num_points
            + int(self.stop_signs.feature_id.shape[0]))


def _finish_polylines(ids, types, speed, pts) -> Polylines:
  counts = np.asarray([len(p) for p in pts], np.int64)
  start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64) if len(counts) else np.zeros(0, np.int64)
  xyz = (np.concatenate([p for p in pts if len(p)], 0) if counts.sum() else np.zeros((0, 3)))
  return Polylines(feature_id=np.asarray(ids, np.int64), feature_type=np.asarray(types, np.int32),
                   speed_limit_mph=np.asarray(speed, np.float32), start=start, count=counts,
                   xyz=np.asarray(xyz, np.float64).reshape(-1, 3),
                   point_feature=np.repeat(np.arange(len(counts), dtype=np.int32), counts))


def _poly_xyz(poly) -> np.ndarray:
  return np.asarray([(p.x, p.y, p.z) for p in poly], np.float64).reshape(-1, 3)


def _pairs(pairs) -> np.ndarray:
  return np.asarray(pairs, np.int64).reshape(-1, 2)


def parse_scenario(proto_or_bytes, source: str = "<scenario>") -> Scenario:
  """Parses a `scenario_pb2.Scenario` (or its serialized bytes) into a `Scenario`.

  Raises `ScenarioError` (one line, naming `source`, the scenario and the field) for a
  scenario that cannot be used: no tracks, tracks of unequal length, a bad current index or SDC index,
  a NaN / inf value (`check_finite`).
  """
  sc = _decode(proto_or_bytes, source)
  sid = sc.scenario_id or "<no id>"
  where = f"{source}: scenario {sid}"
  if not sc.scenario_id:
    raise ScenarioError(f"{source}: field scenario_id is empty")
  if len(sc.tracks) == 0:
    raise ScenarioError(f"{where}: field tracks is empty")
  tracks = _parse_tracks(sc, where)
  feats = _features_by_kind(sc.map_features)
  lanes, lane_graph = _parse_lanes(feats["lane"])
  out = Scenario(
      scenario_id=sc.scenario_id,
      timestamps_seconds=np.asarray(sc.timestamps_seconds, np.float64),
      current_time_index=int(sc.current_time_index),
      sdc_track_index=int(sc.sdc_track_index),
      tracks=tracks,
      lanes=lanes,
      lane_graph=lane_graph,
      road_lines=_parse_polylines(feats["road_line"], "road_line"),
      road_edges=_parse_polylines(feats["road_edge"], "road_edge"),
      crosswalks=_parse_polylines(feats["crosswalk"], "crosswalk"),
      speed_bumps=_parse_polylines(feats["speed_bump"], "speed_bump"),
      driveways=_parse_polylines(feats["driveway"], "driveway"),
      stop_signs=_parse_stop_signs(feats["stop_sign"]),
      dynamic_map_states=_parse_dynamic_map_states(sc.dynamic_map_states),
  )
  check_finite(out, where)
  return out


def _decode(proto_or_bytes, source: str):
  """The Scenario proto itself, or the one parsed from serialized bytes."""
  from waymo_open_dataset.protos import scenario_pb2

  if not isinstance(proto_or_bytes, (bytes, bytearray, memoryview)):
    return proto_or_bytes
  sc = scenario_pb2.Scenario()
  try:
    sc.ParseFromString(bytes(proto_or_bytes))
  except Exception as e:  # protobuf's DecodeError
    raise ScenarioError(f"{source}: not a Scenario proto ({e})") from None
  return sc


def _parse_tracks(sc, where: str) -> Tracks:
  """The tracks of a scenario with at least one track; checks run in the order their errors are reported."""
  T = len(sc.tracks[0].states)
  A = len(sc.tracks)
  arr, valid = _track_states(sc.tracks, T, where)
  if not 0 <= sc.current_time_index < T:
    raise ScenarioError(f"{where}: field current_time_index={sc.current_time_index} outside [0, {T})")
  if not 0 <= sc.sdc_track_index < A:
    raise ScenarioError(f"{where}: field sdc_track_index={sc.sdc_track_index} outside [0, {A})")
  return Tracks(**arr, valid=valid, **_track_roles(sc, where))


def _track_states(tracks, T: int, where: str):
  """({x, y, z, heading, vx, vy, length, width, height}: f64 [A, T], valid: bool [A, T]) of all tracks."""
  A = len(tracks)
  arr = {k: np.zeros((A, T), np.float64) for k in
         ("x", "y", "z", "heading", "vx", "vy", "length", "width", "height")}
  valid = np.zeros((A, T), bool)
  for a, tr in enumerate(tracks):
    if len(tr.states) != T:
      raise ScenarioError(f"{where}: tracks[{a}].states has {len(tr.states)} steps, tracks[0] has {T}")
    for t, s in enumerate(tr.states):
      arr["x"][a, t], arr["y"][a, t], arr["z"][a, t] = s.center_x, s.center_y, s.center_z
      arr["heading"][a, t], arr["vx"][a, t], arr["vy"][a, t] = s.heading, s.velocity_x, s.velocity_y
      arr["length"][a, t], arr["width"][a, t], arr["height"][a, t] = s.length, s.width, s.height
      valid[a, t] = s.valid
  return arr, valid


def _track_roles(sc, where: str) -> dict:
  """The per-track `Tracks` fields other than states: type, id and the role bits ([A] each)."""
  A = len(sc.tracks)
  otype = np.asarray([tr.object_type for tr in sc.tracks], np.int32)
  oid = np.asarray([tr.id for tr in sc.tracks], np.int64)
  if len(np.unique(oid)) != A:
    raise ScenarioError(f"{where}: field tracks.id has duplicate object ids")
  is_sdc = np.zeros(A, bool)
  is_sdc[sc.sdc_track_index] = True
  ooi = np.isin(oid, np.asarray(list(sc.objects_of_interest), np.int64))
  ttp = np.zeros(A, bool)
  diff = np.zeros(A, np.int32)
  for r in sc.tracks_to_predict:
    if not 0 <= r.track_index < A:
      raise ScenarioError(f"{where}: field tracks_to_predict.track_index={r.track_index} outside [0, {A})")
    ttp[r.track_index] = True
    diff[r.track_index] = r.difficulty
  return dict(object_type=otype, object_id=oid, is_sdc=is_sdc, is_object_of_interest=ooi, is_track_to_predict=ttp,
              predict_difficulty=diff)


def _features_by_kind(map_features) -> dict[str, list]:
  """MapFeatures grouped by kind (MAP_KINDS), in proto order; unknown / unset kinds are dropped, as the
  official code does."""
  out = {k: [] for k in MAP_KINDS}
  for mf in map_features:
    kind = mf.WhichOneof("feature_data")
    if kind in out:
      out[kind].append(mf)
  return out


def _parse_lanes(feats) -> tuple[Polylines, LaneGraph]:
  """Lane centres and their connectivity (entry / exit lanes, left / right neighbours)."""
  entry, exit_, left, right = [], [], [], []
  for mf in feats:
    lane = mf.lane
    entry += [(mf.id, o) for o in lane.entry_lanes]
    exit_ += [(mf.id, o) for o in lane.exit_lanes]
    left += [(mf.id, n.feature_id) for n in lane.left_neighbors]
    right += [(mf.id, n.feature_id) for n in lane.right_neighbors]
  lanes = _finish_polylines([mf.id for mf in feats], [mf.lane.type for mf in feats],
                            [mf.lane.speed_limit_mph for mf in feats], [_poly_xyz(mf.lane.polyline) for mf in feats])
  graph = LaneGraph(entry=_pairs(entry), exit=_pairs(exit_), left_neighbor=_pairs(left), right_neighbor=_pairs(right))
  return lanes, graph


def _parse_polylines(feats, kind: str) -> Polylines:
  """Road lines / edges (typed polylines) or crosswalks, speed bumps, driveways (untyped polygons)."""
  if kind in ("road_line", "road_edge"):
    types = [getattr(mf, kind).type for mf in feats]
    pts = [_poly_xyz(getattr(mf, kind).polyline) for mf in feats]
  else:
    types = [0] * len(feats)
    pts = [_poly_xyz(getattr(mf, kind).polygon) for mf in feats]
  return _finish_polylines([mf.id for mf in feats], types, [0.0] * len(feats), pts)


def _parse_stop_signs(feats) -> StopSigns:
  lanes = [(i, l) for i, mf in enumerate(feats) for l in mf.stop_sign.lane]
  pos = [(mf.stop_sign.position.x, mf.stop_sign.position.y, mf.stop_sign.position.z) for mf in feats]
  return StopSigns(feature_id=np.asarray([mf.id for mf in feats], np.int64),
                   position=np.asarray(pos, np.float64).reshape(-1, 3), lanes=_pairs(lanes))


def _parse_dynamic_map_states(dynamic_map_states) -> DynamicMapStates:
  """Signal states per step over the sorted union of the lanes that appear at any step."""
  lane_ids = sorted({ls.lane for dms in dynamic_map_states for ls in dms.lane_states})
  col = {lid: k for k, lid in enumerate(lane_ids)}
  Td, L = len(dynamic_map_states), len(lane_ids)
  state = np.zeros((Td, L), np.int32)
  present = np.zeros((Td, L), bool)
  stop = np.zeros((Td, L, 3), np.float64)
  for t, dms in enumerate(dynamic_map_states):
    for ls in dms.lane_states:
      k = col[ls.lane]
      state[t, k] = ls.state
      present[t, k] = True
      stop[t, k] = (ls.stop_point.x, ls.stop_point.y, ls.stop_point.z)
  return DynamicMapStates(lane_id=np.asarray(lane_ids, np.int64), state=state, present=present, stop_point=stop)


_STATE_FIELDS = {"x": "center_x", "y": "center_y", "z": "center_z", "heading": "heading", "vx": "velocity_x",
                 "vy": "velocity_y", "length": "length", "width": "width", "height": "height"}


def check_finite(sc: Scenario, where: str) -> None:
  """Raises `ScenarioError` naming the first NaN / inf: a track state at a valid step, a map point,
  a stop sign or signal stop point, a timestamp (a NaN there gives NaN metrics downstream, silently)."""
  tr = sc.tracks
  for k, proto_name in _STATE_FIELDS.items():
    bad = ~np.isfinite(getattr(tr, k)) & tr.valid  # invalid steps are ignored everywhere (set to 0 later)
    if bad.any():
      a, t = (int(i) for i in np.argwhere(bad)[0])
      raise ScenarioError(f"{where}: field tracks[{a}].states[{t}].{proto_name} is {getattr(tr, k)[a, t]} "
                          f"(non-finite; track id {int(tr.object_id[a])})")
  for kind, polys in (("lane", sc.lanes), ("road_line", sc.road_lines), ("road_edge", sc.road_edges),
                      ("crosswalk", sc.crosswalks), ("speed_bump", sc.speed_bumps), ("driveway", sc.driveways)):
    bad = ~np.isfinite(polys.xyz)
    if bad.any():
      i, c = (int(j) for j in np.argwhere(bad)[0])
      f = int(polys.point_feature[i])
      raise ScenarioError(f"{where}: field map_features (id {int(polys.feature_id[f])}).{kind} point "
                          f"{i - int(polys.start[f])} {'xyz'[c]} is {polys.xyz[i, c]} (non-finite)")
  bad = ~np.isfinite(sc.stop_signs.position)
  if bad.any():
    i = int(np.argwhere(bad)[0][0])
    raise ScenarioError(f"{where}: field map_features (id {int(sc.stop_signs.feature_id[i])}).stop_sign.position "
                        f"is non-finite")
  dms = sc.dynamic_map_states
  bad = ~np.isfinite(dms.stop_point) & dms.present[..., None]
  if bad.any():
    t, k = (int(j) for j in np.argwhere(bad)[0][:2])
    raise ScenarioError(f"{where}: field dynamic_map_states[{t}].lane_states (lane {int(dms.lane_id[k])}).stop_point "
                        f"is non-finite")
  bad = ~np.isfinite(sc.timestamps_seconds)
  if bad.any():
    raise ScenarioError(f"{where}: field timestamps_seconds[{int(np.argmax(bad))}] is non-finite")


def read_scenarios(path: str, on_error=None):
  """Yields (record index, Scenario) for every record of a WOMD TFRecord file.

  A corrupt record or an unusable scenario is passed to `on_error(index, exception)` and
  skipped when `on_error` is given; otherwise it raises.
  """
  from decompgail_jax.data import tfrecord

  idx = 0
  for offset, data, err in tfrecord.read_tfrecord_resilient(path):
    if err is not None:
      if on_error is None:
        raise err
      on_error(idx, err)
      idx += 1
      continue
    try:
      sc = parse_scenario(data, source=f"{path} record {idx}")
    except ScenarioError as e:
      if on_error is None:
        raise
      on_error(idx, e)
    else:
      yield idx, sc
    idx += 1
