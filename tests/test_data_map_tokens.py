"""Map-token splitting (smart_catk.md 2.2-2.4) on hand-made polylines."""
import numpy as np
import pytest
from waymo_open_dataset.protos import map_pb2, scenario_pb2

import data_protos as dp
from decompgail_jax.data import map_tokens as mt
from decompgail_jax.data import scenario as scn


def line(length, step=0.5, angle=0.0, x0=0.0, y0=0.0):
  s = np.arange(0.0, length + 1e-9, step)
  return np.stack([x0 + s * np.cos(angle), y0 + s * np.sin(angle)], -1)


def test_5m_line_is_one_piece():
  pos, theta = mt.split_polyline(line(5.0))
  # 0.5 m resampling of 5 m: 10 points + the end = 11 = one window, points 0/5/10.
  np.testing.assert_allclose(pos, [[[0, 0], [2.5, 0], [5, 0]]], atol=1e-12)
  np.testing.assert_allclose(theta, [0.0])


def test_10m_diagonal_two_pieces_sharing_end_points():
  a = np.pi / 4
  pos, theta = mt.split_polyline(line(10.0, step=1.0, angle=a))
  assert pos.shape == (2, 3, 2)  # N = 21: windows at 0 and 10, leftover (21 - 11) % 10 = 0
  np.testing.assert_allclose(pos[:, :, 0], np.array([[0, 2.5, 5], [5, 7.5, 10]]) * np.cos(a), atol=1e-9)
  np.testing.assert_allclose(pos[0, 2], pos[1, 0])
  np.testing.assert_allclose(theta, [a, a])


@pytest.mark.parametrize("length,expected", [
    # N = 25: 2 windows, leftover 4 >= 3 -> tail = points 20..24 (10..12 m), indices linspace(0, 4, 3) = 0, 2, 4.
    (12.0, [[0, 2.5, 5], [5, 7.5, 10], [10, 11, 12]]),
    # N = 24: leftover 3 -> tail = points 20..23 (10, 10.5, 11, 11.5), indices floor(0, 1.5, 3) = 0, 1, 3.
    (11.5, [[0, 2.5, 5], [5, 7.5, 10], [10, 10.5, 11.5]]),
    # N = 23: leftover 2 < 3 -> no tail.
    (11.0, [[0, 2.5, 5], [5, 7.5, 10]]),
    # Short runs: N = 4 (0, 0.5, 1, 1.2) -> indices 0, 1, 3; N = 3 -> all three; N = 2 -> nothing.
    (1.2, [[0, 0.5, 1.2]]),
    (0.9, [[0, 0.5, 0.9]]),
    (0.4, []),
])
def test_tail_rule_and_short_runs(length, expected):
  xy = np.concatenate([line(np.floor(length * 2) / 2, step=0.1), [[length, 0.0]]])  # dense, ends exactly at `length`
  pos, _ = mt.split_polyline(xy)
  np.testing.assert_allclose(pos[..., 0], np.asarray(expected, float).reshape(-1, 3), atol=1e-9)
  np.testing.assert_allclose(pos[..., 1], 0.0, atol=1e-12)


def test_gap_over_3m_splits_and_sparse_segments_vanish():
  xy = np.concatenate([line(6.0, step=1.0), line(6.0, step=1.0, x0=20.0)])  # 6 m, a 14 m gap, 6 m
  pos, _ = mt.split_polyline(xy)
  # Each 6 m run: N = 13 -> one window, leftover 2 -> no tail.
  np.testing.assert_allclose(pos[:, 0, 0], [0.0, 20.0])
  np.testing.assert_allclose(pos[:, 2, 0], [5.0, 25.0])
  gap_3 = np.array([[0, 0], [3.0, 0], [6.0, 0]])  # exactly 3 m apart: no break
  assert mt.split_polyline(gap_3)[0].shape == (1, 3, 2)
  assert mt.split_polyline(np.array([[0, 0], [3.01, 0], [6.02, 0]]))[0].shape == (0, 3, 2)


def test_heading_follows_the_polyline():
  xy = np.concatenate([line(5.0, step=1.0), line(5.0, step=1.0, angle=np.pi / 2, x0=5.0)[1:]])  # L shape
  pos, theta = mt.split_polyline(xy)
  np.testing.assert_allclose(pos[1], [[5, 0], [5, 2.5], [5, 5]], atol=1e-9)
  np.testing.assert_allclose(theta, [0.0, np.pi / 2])


def test_polygon_outline_walks_the_long_sides_both_ways():
  rect = np.array([[0, -4], [0, 4], [3, 4], [3, -4]], float)  # |v1 - v0| = 8 > |v2 - v1| = 3
  out = mt.polygon_outline(rect)
  side = np.stack([np.zeros(9), np.arange(-4.0, 4.5)], -1)  # 1 m densified, exact end kept: 9 points
  np.testing.assert_allclose(out, np.concatenate([side, side[::-1], side[::-1] + [3, 0], side + [3, 0]]))
  # Rotated vertex order: now v0 -> v3 / v2 -> v1 are the long sides.
  out2 = mt.polygon_outline(np.roll(rect, 1, axis=0))
  assert out2.shape == (36, 2)
  np.testing.assert_allclose(out2[:9], np.stack([np.full(9, 3.0), np.arange(-4.0, 4.5)], -1))


def test_light_types_by_substring():
  enum = map_pb2.TrafficSignalLaneState.State
  expect = {"LANE_STATE_UNKNOWN": 1, "LANE_STATE_ARROW_STOP": 2, "LANE_STATE_ARROW_CAUTION": 4,
            "LANE_STATE_ARROW_GO": 3, "LANE_STATE_STOP": 2, "LANE_STATE_CAUTION": 4, "LANE_STATE_GO": 3,
            "LANE_STATE_FLASHING_STOP": 2, "LANE_STATE_FLASHING_CAUTION": 4}
  assert set(expect) == set(enum.keys())
  np.testing.assert_array_equal(mt.light_of_state([enum.Value(k) for k in expect]), list(expect.values()))
  assert mt.light_of_state([99])[0] == mt.LIGHT_UNKNOWN


def test_scenario_pieces_types_lights_and_order():
  p = mt.scenario_pieces(scn.parse_scenario(dp.make_scenario()))
  # surface lane 13 m (drop last vertex -> 12 m: 3 pieces), freeway / bike / stop-sign lane 6 m -> 5 m: 1 each,
  # road edge 1, road line 1, 3 polygons x 6 (two 16 m / 15 m runs, split by the 8.5 m jump: 3 + 3).
  assert p.num_pieces == 3 + 1 + 1 + 1 + 1 + 1 + 18
  np.testing.assert_array_equal(p.pl_type[:8], [0, 0, 0, 0, 0, 0, 1, 2])
  np.testing.assert_array_equal(p.point_type[:8], [1, 1, 1, 0, 3, 2, 4, 6])  # stop-sign lane -> 2, edge BOUNDARY -> 4
  np.testing.assert_array_equal(p.light[:8], [2, 2, 2, 3, 0, 0, 0, 0])  # STOP, ARROW_GO -> GO, none
  assert np.all(p.point_type[8:] == 9) and np.all(p.pl_type[8:] == 3) and np.all(p.light[8:] == 0)
  np.testing.assert_allclose(p.pos[2], [[10, 0], [11, 0], [12, 0]])  # the 12 m tail


def _scenario_with_lanes(lanes):
  sc = scenario_pb2.Scenario.FromString(dp.make_scenario("m", with_map=False, n_dynamic=0))
  for fid, xy in lanes:
    mf = sc.map_features.add(id=fid)
    mf.lane.type = map_pb2.LaneCenter.TYPE_SURFACE_STREET
    dp.add_polyline(mf.lane.polyline, xy)
  return scn.parse_scenario(sc)


def test_last_vertex_dropped_and_short_features_skipped():
  p = mt.scenario_pieces(_scenario_with_lanes([(1, [(0, 0), (0.5, 0), (1.0, 0), (1.5, 0)]), (2, [(0, 9), (1, 9), (2, 9)])]))
  # Lane 1 -> (0, 0.5, 1.0) after dropping 1.5; lane 2 has 2 points left -> skipped.
  assert p.num_pieces == 1
  np.testing.assert_allclose(p.pos[0], [[0, 0], [0.5, 0], [1.0, 0]])


def test_empty_map_gets_one_dummy_piece():
  p = mt.scenario_pieces(_scenario_with_lanes([]))
  assert p.num_pieces == 1 and np.all(p.pos == 6e4) and p.point_type[0] == p.pl_type[0] == p.light[0] == 0


def test_select_nearest():
  p = mt.MapPieces(pos=np.stack([np.stack([np.arange(10.0), np.zeros(10)], -1)] * 3, 1), theta=np.zeros(10),
                   point_type=np.zeros(10, np.int32), pl_type=np.zeros(10, np.int32), light=np.zeros(10, np.int32))
  # Distances from x = 7.2: 7 -> 0.2, 8 -> 0.8, 6 -> 1.2, 9 -> 1.8; kept in their original order.
  np.testing.assert_array_equal(mt.select_nearest(p, [7.2, 0.0], 3), [6, 7, 8])
  np.testing.assert_array_equal(mt.select_nearest(p, [7.2, 0.0], 4), [6, 7, 8, 9])
  np.testing.assert_array_equal(mt.select_nearest(p, [0, 0], 20), np.arange(10))
