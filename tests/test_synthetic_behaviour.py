"""Synthetic WOMD world: human kinematics, no expert collisions or off-road, signal compliance."""
import numpy as np
import pytest

from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.data.synthetic import behaviour, generate, signals, stats
from decompgail_jax.data.synthetic.roads import FAMILIES


@pytest.fixture(scope="module")
def sample():
  # One scenario of every road family plus two random ones.
  scs = [parse_scenario(generate.generate_scenario(5, i, family=f)) for i, f in enumerate(FAMILIES)]
  scs += [parse_scenario(generate.generate_scenario(5, 100 + i)) for i in range(2)]
  return scs


def test_vehicle_kinematics_in_human_ranges(sample):
  for sc in sample:
    speed, acc, yaw = stats.kinematics(sc)
    veh = sc.tracks.object_type == 1
    assert np.nanmax(speed[veh]) < 35.0
    assert np.nanmax(np.abs(acc[veh])) < 8.0
    assert np.nanmax(np.abs(yaw[veh])) < 1.5
    # Somebody moves in every scene.
    assert np.nanmax(speed[veh]) > 3.0


def test_no_expert_collisions_or_offroad(sample):
  for sc in sample:
    coll, pairs = stats.collisions(sc)
    # No two valid boxes overlap, whatever their types (vehicles, pedestrians, cyclists, objects).
    assert pairs == [], sc.scenario_id
    veh = sc.tracks.object_type == 1
    vi = np.nonzero(veh)[0]
    assert not stats.offroad(sc, vi).any(), sc.scenario_id


def test_signal_compliance_and_phase_changes():
  changed = 0
  for i in range(3):
    sc = parse_scenario(generate.generate_scenario(6, i, family="signal4"))
    dms = sc.dynamic_map_states
    assert dms.lane_id.size > 0 and dms.present.all()
    assert stats.red_light_violations(sc) == []
    changed += int((np.diff(dms.state, axis=0) != 0).any())
  assert changed >= 1


def test_lanes_on_road_and_edges_wound_with_road_on_the_left(sample):
  for sc in sample:
    assert not stats.offroad_points(sc.road_edges, sc.lanes.xyz[:, :2]).any(), sc.scenario_id
    # A point 1 m to the right of the middle of every road edge is off-road.
    for f in range(sc.road_edges.num_features):
      p = sc.road_edges.points(f)[:, :2]
      m = len(p) // 2
      t = (p[m + 1] - p[m - 1]) / np.hypot(*(p[m + 1] - p[m - 1]))
      q = p[m] + np.array([t[1], -t[0]]) * 1.0
      assert stats.offroad_points(sc.road_edges, q[None])[0]


def test_signal_plan_golden():
  # Group 0 green 10 s, amber 3 s, all-red 2 s; then group 1 the same: cycle 30 s.
  plan = signals.SignalPlan(group=np.array([0, 1, 0]), arrow=np.array([False, False, True]),
                            ends=np.array([10.0, 13.0, 15.0, 25.0, 28.0, 30.0]),
                            kinds=np.array([2, 3, 4, 2, 3, 4]), groups=np.array([0, 0, 0, 1, 1, 1]), offset=0.0)
  st = signals.lane_states(plan, np.array([5.0, 11.0, 14.0, 20.0, 26.0, 31.0]))
  GO, CAUTION, STOP, ARROW_STOP = signals.GO, signals.CAUTION, signals.STOP, signals.ARROW_STOP
  np.testing.assert_array_equal(st, [[GO, STOP, GO], [CAUTION, STOP, CAUTION], [STOP, STOP, ARROW_STOP],
                                     [STOP, GO, ARROW_STOP], [STOP, CAUTION, ARROW_STOP], [GO, STOP, GO]])
  # Crosswalk of group 1 (walk while group 1 is green, in the first 60 % = 6 s of it).
  walk = signals.walk_allowed(plan, np.array([1, -1]), np.array([5.0, 16.0, 22.0]))
  np.testing.assert_array_equal(walk, [[False, True], [True, True], [False, True]])


def test_random_plans_never_give_both_groups_green():
  rng = np.random.default_rng(0)
  for _ in range(20):
    plan = signals.make_plan(np.array([0, 0, 1, 1]), np.array([False, True, False, rng.random() < 0.5]), rng)
    st = signals.lane_states(plan, np.arange(0, 120, 0.1))
    green = np.isin(st, [signals.GO, signals.ARROW_GO, signals.CAUTION, signals.ARROW_CAUTION])
    assert not (green[:, :2].any(1) & green[:, 2:].any(1)).any()


def test_box_overlap_golden():
  # Two 2x2 boxes; the second rotated by 45 deg reaches x = cx - sqrt(2).
  def pair(cx, rot):
    sq = stats.box_corners(np.array([0.0, cx]), np.array([0.0, 0.0]), np.array([0.0, rot]), np.array([2.0, 2.0]),
                           np.array([2.0, 2.0]))
    return stats._sat_overlap(sq[:1], sq[1:])[0]
  assert pair(1.9, 0.0) and not pair(2.1, 0.0)
  assert pair(2.3, np.pi / 4)      # 2.3 - 1.414 = 0.886 < 1
  assert not pair(2.5, np.pi / 4)  # 2.5 - 1.414 = 1.086 > 1


def test_box_overlap_matches_corner_sat():
  # The simulator's closed-form separating-axis test agrees with the corner-based one of the stats.
  rng = np.random.default_rng(0)
  a = [rng.uniform(-3, 3, 500), rng.uniform(-3, 3, 500), rng.uniform(-4, 4, 500), rng.uniform(0.5, 8, 500),
       rng.uniform(0.5, 3, 500)]
  b = [rng.uniform(-3, 3, 500), rng.uniform(-3, 3, 500), rng.uniform(-4, 4, 500), rng.uniform(0.5, 8, 500),
       rng.uniform(0.5, 3, 500)]
  ref = stats._sat_overlap(stats.box_corners(*a), stats.box_corners(*b))
  np.testing.assert_array_equal(behaviour._box_overlap(*a, *b), ref)
  assert 0.2 < ref.mean() < 0.8  # both outcomes are exercised


def test_truncate_overlaps_ends_the_mover_at_its_first_overlap():
  # A parked car (kind 1) at x = 0 and a driver (kind 0) moving +1 m per step from x = -10: 4.5 x 2 m boxes
  # (+0.1 m margin) touch once the centres are 4.6 m apart, i.e. at x = -4.5 (step 6, -10 + 6 > -4.6).
  T = 12
  x = np.stack([np.zeros(T), -10.0 + np.arange(T)])
  y, h = np.zeros((2, T)), np.zeros((2, T))
  valid = np.ones((2, T), bool)
  n = behaviour._truncate_overlaps(x, y, h, np.array([4.5, 4.5]), np.array([2.0, 2.0]), valid,
                                   np.array([behaviour.KIND_PARKED, behaviour.KIND_DRIVER]))
  assert n == 1
  assert valid[0].all() and valid[1, :6].all() and not valid[1, 6:].any()
