"""Scenario parsing on protos built in the test: every map kind, testing split, OTHER type, invalid steps."""
import numpy as np
import pytest
from waymo_open_dataset.protos import scenario_pb2

import data_protos as dp
from decompgail_jax.data import scenario as scn
from decompgail_jax.data import tfrecord
from decompgail_jax.errors import ScenarioError


def test_tracks_roles_and_invalid_steps():
  sc = scn.parse_scenario(dp.make_scenario("abc", invalid_track=3))
  tr = sc.tracks
  assert sc.scenario_id == "abc" and sc.num_steps == 91 and sc.current_time_index == 10
  assert tr.x.shape == (4, 91) and tr.valid.shape == (4, 91)
  np.testing.assert_array_equal(tr.object_type, [1, 2, 3, 4])  # ..., OTHER = 4
  np.testing.assert_array_equal(tr.object_id, [1000, 1001, 1002, 1003])
  np.testing.assert_array_equal(tr.is_sdc, [1, 0, 0, 0])
  np.testing.assert_array_equal(tr.is_track_to_predict, [0, 1, 0, 0])
  np.testing.assert_array_equal(tr.is_object_of_interest, [0, 0, 1, 0])
  np.testing.assert_array_equal(tr.predict_difficulty, [0, 1, 0, 0])
  # Track 3 is valid at steps 5..10 only; its invalid steps hold zeros.
  np.testing.assert_array_equal(np.nonzero(tr.valid[3])[0], np.arange(5, 11))
  assert np.all(tr.x[3, ~tr.valid[3]] == 0) and np.all(tr.length[3, ~tr.valid[3]] == 0)
  # Track 1 at step 20: x = 10 * 1 + (1 + 1) * 0.1 * 20 = 14, y = 2, height 1.5 + 0.2.
  assert tr.x[1, 20] == pytest.approx(14.0) and tr.y[1, 20] == 2.0 and tr.height[1, 20] == pytest.approx(1.7)
  np.testing.assert_array_equal(sc.sim_agent_mask, [1, 1, 1, 1])
  np.testing.assert_array_equal(sc.evaluated_mask, [1, 1, 0, 0])


def test_every_map_kind():
  sc = scn.parse_scenario(dp.make_scenario())
  assert sc.map_feature_counts() == {"lane": 4, "road_line": 1, "road_edge": 2, "stop_sign": 1, "crosswalk": 1,
                                     "speed_bump": 1, "driveway": 1}
  np.testing.assert_array_equal(sc.lanes.feature_id, [100, 101, 102, 103])
  np.testing.assert_array_equal(sc.lanes.feature_type, [2, 1, 3, 0])  # surface, freeway, bike, undefined
  np.testing.assert_array_equal(sc.lanes.count, [14, 7, 7, 7])  # 13 m and 6 m at 1 m spacing
  assert sc.lanes.speed_limit_mph[0] == 25.0
  np.testing.assert_array_equal(sc.lane_graph.exit, [[100, 101]])
  np.testing.assert_array_equal(sc.road_lines.feature_type, [1])  # BROKEN_SINGLE_WHITE
  np.testing.assert_array_equal(sc.road_edges.feature_type, [1, 2])  # BOUNDARY, MEDIAN
  np.testing.assert_array_equal(sc.road_edges.count, [7, 1])
  np.testing.assert_array_equal(sc.stop_signs.lanes, [[0, 103]])
  np.testing.assert_allclose(sc.stop_signs.position, [[6.0, -3.0, 0.0]])
  np.testing.assert_allclose(sc.crosswalks.points(0)[:, :2], [[20, -4], [20, 4], [23, 4], [23, -4]])
  assert sc.speed_bumps.num_points == sc.driveways.num_points == 4
  # 14 + 7 + 7 + 7 lane + 7 line + 8 edge + 3 * 4 polygon points + 1 stop sign = 63.
  assert sc.num_map_points() == 63
  d = sc.dynamic_map_states
  np.testing.assert_array_equal(d.lane_id, [100, 101])
  assert d.state.shape == (91, 2)
  assert np.all(d.state[:, 0] == 4) and np.all(d.state[:, 1] == 3)  # STOP, ARROW_GO
  np.testing.assert_allclose(d.stop_point[10, 0], [12.0, 0.0, 0.0])


def test_testing_split_has_11_steps():
  sc = scn.parse_scenario(dp.make_scenario("t", num_steps=11))
  assert sc.num_steps == 11 and sc.tracks.x.shape == (4, 11) and sc.dynamic_map_states.num_steps == 11
  assert sc.timestamps_seconds.shape == (11,)


def test_unusable_scenarios_are_one_line_errors():
  with pytest.raises(ScenarioError, match=r"src: scenario e: field tracks is empty"):
    scn.parse_scenario(scenario_pb2.Scenario(scenario_id="e").SerializeToString(), source="src")
  with pytest.raises(ScenarioError, match="not a Scenario proto"):
    scn.parse_scenario(b"\xff\xff\xff", source="src")
  sc = scenario_pb2.Scenario.FromString(dp.make_scenario("b"))
  sc.sdc_track_index = 9
  with pytest.raises(ScenarioError, match="field sdc_track_index=9"):
    scn.parse_scenario(sc)


def test_read_scenarios_reports_and_skips(tmp_path):
  path = str(tmp_path / "s.tfrecord")
  tfrecord.write_tfrecord(path, [dp.make_scenario("a"), b"garbage", dp.make_scenario("c")])
  errs = []
  got = [(i, s.scenario_id) for i, s in scn.read_scenarios(path, on_error=lambda i, e: errs.append((i, str(e))))]
  assert got == [(0, "a"), (2, "c")]
  assert len(errs) == 1 and errs[0][0] == 1 and f"{path} record 1" in errs[0][1]
  with pytest.raises(ScenarioError):
    list(scn.read_scenarios(path))
