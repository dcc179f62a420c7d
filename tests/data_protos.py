"""Builds small `scenario_pb2.Scenario` protos for the data-layer tests (no TensorFlow, no WOMD files)."""
from __future__ import annotations

import numpy as np
from waymo_open_dataset.protos import map_pb2, scenario_pb2

# Feature ids used by `make_scenario`.
LANE_SURFACE_ID, LANE_FREEWAY_ID, LANE_BIKE_ID, LANE_STOP_ID = 100, 101, 102, 103
ROAD_LINE_ID, ROAD_EDGE_ID, SHORT_EDGE_ID = 200, 300, 301
STOP_SIGN_ID, CROSSWALK_ID, SPEED_BUMP_ID, DRIVEWAY_ID = 400, 500, 600, 700


def add_polyline(field, xy, z=0.0):
  for x, y in xy:
    p = field.add()
    p.x, p.y, p.z = float(x), float(y), float(z)


def straight(x0, y0, length, step=1.0, axis=0):
  """Points every `step` m from (x0, y0) along x (axis 0) or y (axis 1), `length` m long."""
  s = np.arange(0.0, length + 1e-9, step)
  return [(x0 + v, y0) if axis == 0 else (x0, y0 + v) for v in s]


def make_scenario(sid: str = "s0", num_steps: int = 91, types=(1, 2, 3, 4), with_map: bool = True,
                  invalid_track: int | None = None, n_dynamic: int | None = None, shift: float = 0.0) -> bytes:
  """A serialized Scenario: tracks of the given proto types moving along +x, SDC = track 0,
  tracks_to_predict = [1], objects_of_interest = [id of track 2].

  Track k starts at (shift + 10 k, 2 k) with speed 1 + k m/s; `invalid_track` is valid only at
  steps 5..current (other steps hold zeros). Map: lanes (surface 12 m, freeway, bike, one under a
  stop sign), a road line, road edges (one of 1 point, dropped), a crosswalk, a speed bump, a
  driveway and a stop sign; dynamic states: surface lane STOP, freeway ARROW_GO (n_dynamic steps).
  """
  sc = scenario_pb2.Scenario()
  sc.scenario_id = sid
  sc.current_time_index = 10
  sc.sdc_track_index = 0
  sc.timestamps_seconds.extend([0.1 * t for t in range(num_steps)])
  for k, ty in enumerate(types):
    tr = sc.tracks.add()
    tr.id = 1000 + k
    tr.object_type = ty
    for t in range(num_steps):
      s = tr.states.add()
      ok = invalid_track != k or 5 <= t <= 10
      if ok:
        s.center_x, s.center_y, s.center_z = shift + 10 * k + (1 + k) * 0.1 * t, 2.0 * k, 0.5
        s.heading, s.velocity_x, s.velocity_y = 0.0, 1.0 + k, 0.0
        s.length, s.width, s.height = 4.0 + k, 2.0, 1.5 + 0.01 * t
        s.valid = True
  sc.tracks_to_predict.add(track_index=1, difficulty=1)
  if len(types) > 2:
    sc.objects_of_interest.append(1002)
  if with_map:
    def lane(fid, ltype, xy):
      mf = sc.map_features.add()
      mf.id = fid
      mf.lane.type = ltype
      mf.lane.speed_limit_mph = 25.0
      add_polyline(mf.lane.polyline, xy)
      return mf
    m = lane(LANE_SURFACE_ID, map_pb2.LaneCenter.TYPE_SURFACE_STREET, straight(shift, 0, 13.0))
    m.lane.exit_lanes.append(LANE_FREEWAY_ID)
    lane(LANE_FREEWAY_ID, map_pb2.LaneCenter.TYPE_FREEWAY, straight(shift + 13, 0, 6.0))
    lane(LANE_BIKE_ID, map_pb2.LaneCenter.TYPE_BIKE_LANE, straight(shift, 3, 6.0))
    lane(LANE_STOP_ID, map_pb2.LaneCenter.TYPE_UNDEFINED, straight(shift, -3, 6.0))
    mf = sc.map_features.add(id=ROAD_LINE_ID)
    mf.road_line.type = map_pb2.RoadLine.TYPE_BROKEN_SINGLE_WHITE
    add_polyline(mf.road_line.polyline, straight(shift, 1.5, 6.0))
    mf = sc.map_features.add(id=ROAD_EDGE_ID)
    mf.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY
    add_polyline(mf.road_edge.polyline, straight(shift, -5, 6.0))
    mf = sc.map_features.add(id=SHORT_EDGE_ID)
    mf.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_MEDIAN
    add_polyline(mf.road_edge.polyline, [(shift, 7.0)])
    mf = sc.map_features.add(id=STOP_SIGN_ID)
    mf.stop_sign.lane.append(LANE_STOP_ID)
    mf.stop_sign.position.x, mf.stop_sign.position.y = shift + 6.0, -3.0
    for fid, kind in ((CROSSWALK_ID, "crosswalk"), (SPEED_BUMP_ID, "speed_bump"), (DRIVEWAY_ID, "driveway")):
      mf = sc.map_features.add(id=fid)
      x0 = shift + (20.0 if kind == "crosswalk" else 30.0 if kind == "speed_bump" else 40.0)
      add_polyline(getattr(mf, kind).polygon, [(x0, -4), (x0, 4), (x0 + 3, 4), (x0 + 3, -4)])
  nd = num_steps if n_dynamic is None else n_dynamic
  for t in range(nd):
    dms = sc.dynamic_map_states.add()
    ls = dms.lane_states.add(lane=LANE_SURFACE_ID, state=map_pb2.TrafficSignalLaneState.LANE_STATE_STOP)
    ls.stop_point.x, ls.stop_point.y = shift + 12.0, 0.0
    ls = dms.lane_states.add(lane=LANE_FREEWAY_ID, state=map_pb2.TrafficSignalLaneState.LANE_STATE_ARROW_GO)
    ls.stop_point.x, ls.stop_point.y = shift + 13.0, 0.0
  return sc.SerializeToString()
