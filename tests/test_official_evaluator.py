"""The official WOSAC evaluator through the bridge (.venv-wosac, TensorFlow in a subprocess).

Synthetic scenarios (decompgail_jax.official.scenes): log replay must score perfectly on the
indicator metrics, the adversarial rollouts must show their designed collisions, off-road excursions
and red-light runs. Skipped only when .venv-wosac cannot be created.
"""
import ast
import subprocess

import pytest

import official_cases as oc
from decompgail_jax.errors import UserError
from decompgail_jax.official import bridge, scenes
from decompgail_jax.submission import save_rollouts_npz

pytestmark = pytest.mark.official

FIELDS = ("metametric", "average_displacement_error", "min_average_displacement_error", "linear_speed_likelihood",
          "linear_acceleration_likelihood", "angular_speed_likelihood", "angular_acceleration_likelihood",
          "distance_to_nearest_object_likelihood", "collision_indication_likelihood", "time_to_collision_likelihood",
          "distance_to_road_edge_likelihood", "offroad_indication_likelihood", "traffic_light_violation_likelihood",
          "simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate")
# Bernoulli likelihood of an indicator that never fires, in the log and in all 32 rollouts: the smoothed
# p(no event) = (32 + a) / (32 + 2a) with a = 0.001, i.e. 32.001 / 32.002 = 0.99996875.
PERFECT_BERNOULLI = 32.001 / 32.002


@pytest.mark.parametrize("base", ["a", "b"])
def test_log_replay_is_sane(base):
  m = oc.official_results()[oc.case_id(base, "log")]
  assert set(m) == set(FIELDS)
  assert m["average_displacement_error"] == 0.0 and m["min_average_displacement_error"] == 0.0
  assert m["simulated_collision_rate"] == 0.0
  assert m["simulated_offroad_rate"] == 0.0
  assert m["simulated_traffic_light_violation_rate"] == 0.0
  for k in ("collision_indication_likelihood", "offroad_indication_likelihood", "traffic_light_violation_likelihood"):
    assert m[k] == pytest.approx(PERFECT_BERNOULLI, abs=1e-6), k
  # Identical rollouts = the log: histogram likelihoods are the log's own bin frequencies (high, not 1).
  assert m["linear_speed_likelihood"] > 0.9 and m["linear_acceleration_likelihood"] > 0.9
  assert m["time_to_collision_likelihood"] > 0.99
  assert 0.8 < m["metametric"] <= 1.0


@pytest.mark.parametrize("base", ["a", "b"])
def test_adversarial_rollouts_are_caught(base):
  res = oc.official_results()
  log, adv = res[oc.case_id(base, "log")], res[oc.case_id(base, "adversarial")]
  # Rates are over (rollout, evaluated agent) pairs: 32 rollouts x 4 evaluated agents = 128. The rollouts
  # cycle over 5 kinds (r % 5). Off-road: the SDC's drift (r = 1, 6, ..., 31: 7 rollouts) and its 1.6x run
  # (r = 2, 7, ..., 27: 6 rollouts), which leaves the road loop at x = 70 near the end: 13 / 128.
  assert adv["simulated_offroad_rate"] == 13 / 128
  # Red light: the 1.6x run crosses the stop line at future step ~32 (< step 55, still red): 6 / 128.
  assert adv["simulated_traffic_light_violation_rate"] == 6 / 128
  # Collisions, 2 evaluated agents each: the follower merging onto the SDC (r = 0, 5, ..., 30: 7 rollouts)
  # and the pedestrian jumping onto the SDC's path (r = 3, 8, ..., 28: 6 rollouts): (7 + 6) * 2 / 128.
  assert adv["simulated_collision_rate"] == 26 / 128
  assert adv["min_average_displacement_error"] == 0.0  # rollouts 4, 9, ... are the log itself
  assert adv["average_displacement_error"] > 1.0
  for k in ("collision_indication_likelihood", "offroad_indication_likelihood", "traffic_light_violation_likelihood",
            "metametric"):
    assert adv[k] < log[k] - 0.01, k


def test_invariance_to_frame():
  """Scenario b is scenario a moved to a far origin and rotated (other seed): the indicator rates agree."""
  res = oc.official_results()
  for kind in ("log", "adversarial"):
    a, b = res[oc.case_id("a", kind)], res[oc.case_id("b", kind)]
    for k in ("simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate"):
      assert a[k] == b[k], (kind, k)


def test_worker_reads_both_configs_from_the_package_textprotos():
  """Workaround 1 (absolute textproto path): 2024 weights road edge 0.1 / TL 0.0, 2025 0.05 / 0.05 (wosac.md 7)."""
  if not bridge.ensure_official_env()[0]:
    pytest.skip("official WOSAC evaluator unavailable: bin/setup_official failed")
  code = ("import sys; sys.path.insert(0, sys.argv[1]); import worker\n"
          "for n in ('2025', '2024'):\n"
          "  c = worker.load_config(n)\n"
          "  print(n, c.distance_to_road_edge.metametric_weight, c.traffic_light_violation.metametric_weight,"
          " c.collision_indication.metametric_weight)\n")
  out = subprocess.run([str(bridge.official_python()), "-c", code, str(bridge.WORKER.parent)], capture_output=True,
                       text=True, cwd="/", check=True).stdout.split()
  assert [float(v) for v in out[1:4]] == pytest.approx([0.05, 0.05, 0.25])
  assert [float(v) for v in out[5:8]] == pytest.approx([0.1, 0.0, 0.25])


def test_missing_agent_is_a_one_line_error(tmp_path):
  tfr, _, parsed, merged = oc.case_data()
  sid = oc.case_id("a", "log")
  i = list(merged["scenario_id"]).index(sid)
  bad = {k: v[i:i + 1].copy() for k, v in merged.items()}
  victim = int(bad["object_id"][0, 1])
  bad["object_id"][0, 1] = -1
  path = str(tmp_path / "bad.npz")
  save_rollouts_npz(path, bad)
  with pytest.raises(UserError, match=f"scenario {sid}: sim agent {victim} is missing"):
    bridge.run_official([tfr], path, progress=False)


def test_unknown_scenario_and_config_errors(tmp_path):
  tfr, npz, _, _ = oc.case_data()
  with pytest.raises(UserError, match="no rollouts for scenario nope"):
    bridge.run_official([tfr], npz, scenario_ids=["nope"], progress=False)
  with pytest.raises(UserError, match="unknown WOSAC config '2023'"):
    bridge.run_official([tfr], npz, config_name="2023", progress=False)
  other = str(tmp_path / "other.tfrecord")
  from decompgail_jax.data.tfrecord import write_tfrecord
  write_tfrecord(other, [scenes.make_scenario("unrelated").SerializeToString()])
  with pytest.raises(UserError, match="is not in the scenario files"):
    bridge.run_official([other], npz, progress=False)


def test_worker_never_imports_jax_or_the_library():
  tree = ast.parse(open(bridge.WORKER).read())
  mods = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      mods |= {a.name.split(".")[0] for a in node.names}
    elif isinstance(node, ast.ImportFrom) and node.module:
      mods.add(node.module.split(".")[0])
  assert "jax" not in mods and "decompgail_jax" not in mods and "flax" not in mods
  assert {"tensorflow", "waymo_open_dataset"} <= mods



def test_setup_failure_is_reported_not_raised(tmp_path, monkeypatch):
  fake = tmp_path / "setup_official"
  fake.write_text("#!/usr/bin/env bash\necho 'python3.11 not found' >&2\nexit 2\n")
  fake.chmod(0o755)
  monkeypatch.setattr(bridge, "SETUP", fake)
  ok, why = bridge.ensure_official_env()
  assert not ok and "exited 2" in why and "python3.11 not found" in why
