"""Synthetic WOMD world: the protos are complete, WOMD-shaped and round-trip through our parser."""
import re

import numpy as np
import pytest
from waymo_open_dataset.protos import scenario_pb2

from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.data.synthetic import generate

N = 6


@pytest.fixture(scope="module")
def train():
  raw = [generate.generate_scenario(3, i, "train") for i in range(N)]
  return raw, [scenario_pb2.Scenario.FromString(b) for b in raw], [parse_scenario(b) for b in raw]


def test_ids_timestamps_and_roles(train):
  _, protos, scs = train
  ids = [p.scenario_id for p in protos]
  assert all(re.fullmatch(r"[0-9a-f]{16}", i) for i in ids)
  assert len(set(ids)) == N
  for p, sc in zip(protos, scs):
    # 91 steps at 10 Hz: 0.0, 0.1, ..., 9.0.
    np.testing.assert_allclose(np.asarray(p.timestamps_seconds), np.arange(91) * 0.1, atol=1e-9)
    assert p.current_time_index == 10
    assert all(len(t.states) == 91 for t in p.tracks)
    assert 8 <= len(p.tracks) <= 128
    assert len({t.id for t in p.tracks}) == len(p.tracks)
    sdc = p.tracks[p.sdc_track_index]
    assert sdc.object_type == 1 and all(s.valid for s in sdc.states)
    assert 1 <= len(p.tracks_to_predict) <= 8
    for r in p.tracks_to_predict:
      assert r.track_index != p.sdc_track_index
      assert p.tracks[r.track_index].states[10].valid
      assert r.difficulty in (1, 2)
    track_ids = {t.id for t in p.tracks}
    assert set(p.objects_of_interest) <= track_ids
    assert sc.tracks.num_tracks == len(p.tracks)


def test_invalid_states_are_all_zero_and_valid_boxes_positive(train):
  _, _, scs = train
  for sc in scs:
    tr = sc.tracks
    inv = ~tr.valid
    for f in ("x", "y", "z", "heading", "vx", "vy", "length", "width", "height"):
      assert np.all(getattr(tr, f)[inv] == 0.0), f
    assert np.all(tr.length[tr.valid] > 0.1) and np.all(tr.width[tr.valid] > 0.1)
    # Global frame: WOMD-like coordinates far from the origin for at least one scene.
  assert max(np.abs(sc.tracks.x[sc.tracks.valid]).mean() for sc in scs) > 500.0


def test_map_features_unique_and_references_resolve(train):
  _, protos, _ = train
  for p in protos:
    ids = [f.id for f in p.map_features]
    assert len(ids) == len(set(ids))
    lanes = {f.id: f.lane for f in p.map_features if f.WhichOneof("feature_data") == "lane"}
    assert lanes
    kinds = {f.WhichOneof("feature_data") for f in p.map_features}
    assert {"lane", "road_edge"} <= kinds
    for fid, ln in lanes.items():
      assert ln.type in (1, 2, 3) and ln.speed_limit_mph > 0
      assert len(ln.polyline) >= 2
      pts = np.array([(q.x, q.y) for q in ln.polyline])
      step = np.hypot(*np.diff(pts, axis=0).T)
      assert step.max() <= 1.0 + 1e-6  # ~1 m spacing
      for other in list(ln.entry_lanes) + list(ln.exit_lanes):
        assert other in lanes
      for nb in list(ln.left_neighbors) + list(ln.right_neighbors):
        assert nb.feature_id in lanes
        assert 0 <= nb.self_start_index <= nb.self_end_index < len(ln.polyline)
        assert 0 <= nb.neighbor_start_index <= nb.neighbor_end_index < len(lanes[nb.feature_id].polyline)
    for f in p.map_features:
      k = f.WhichOneof("feature_data")
      if k == "stop_sign":
        assert f.stop_sign.lane and all(l in lanes for l in f.stop_sign.lane)
      elif k == "crosswalk":
        assert len(f.crosswalk.polygon) == 4
      elif k == "road_edge":
        assert f.road_edge.type in (1, 2) and len(f.road_edge.polyline) >= 2
    assert len(p.dynamic_map_states) == 91
    for d in p.dynamic_map_states:
      for ls in d.lane_states:
        assert ls.lane in lanes
        assert ls.state in (1, 2, 3, 4, 5, 6)
        first = lanes[ls.lane].polyline[0]
        # The stop point is the controlled lane's first vertex, as in WOMD.
        assert (ls.stop_point.x, ls.stop_point.y, ls.stop_point.z) == (first.x, first.y, first.z)


def test_round_trip_through_parser(train):
  raw, protos, scs = train
  for b, p, sc in zip(raw, protos, scs):
    assert p.SerializeToString(deterministic=True) == b  # canonical bytes
    assert sc.scenario_id == p.scenario_id
    assert sc.num_steps == 91 and sc.dynamic_map_states.num_steps == 91
    assert sc.lanes.num_features == sum(f.WhichOneof("feature_data") == "lane" for f in p.map_features)
    k = 7
    s = p.tracks[k % len(p.tracks)].states[10]
    a = k % len(p.tracks)
    assert (sc.tracks.x[a, 10], sc.tracks.y[a, 10], sc.tracks.valid[a, 10]) == (s.center_x, s.center_y, s.valid)
    assert sc.tracks.is_sdc[p.sdc_track_index]


def test_test_split_keeps_eleven_steps():
  b = generate.generate_scenario(3, 0, "test")
  p = scenario_pb2.Scenario.FromString(b)
  sc = parse_scenario(b)
  assert len(p.timestamps_seconds) == 11 and sc.num_steps == 11
  assert all(len(t.states) == 11 for t in p.tracks)
  assert len(p.dynamic_map_states) == 11
  assert all(any(s.valid for s in t.states) for t in p.tracks)
  assert all(s.valid for s in p.tracks[p.sdc_track_index].states)
  assert all(p.tracks[r.track_index].states[10].valid for r in p.tracks_to_predict)
  # A different split gives a different scenario id for the same index.
  assert p.scenario_id != scenario_pb2.Scenario.FromString(generate.generate_scenario(3, 0, "train")).scenario_id
