"""JAX WOSAC metrics (decompgail_jax.metrics.evaluate.evaluate_rollouts) vs the official evaluator, per scenario.

Cases (tests/official_cases.py): log replay, constant velocity, noisy and adversarially perturbed
rollouts (collisions, off-road drift, a red-light runner) on a signalised synthetic road, one of the
scenarios far from the origin and rotated. Targets (issue 4): metametric within 1e-4, every
likelihood within 5e-4, ADE / minADE within 1e-4 m, the three rates exact.
"""
import numpy as np
import pytest

import official_cases as oc

pytestmark = pytest.mark.official

LIKELIHOODS = ("linear_speed_likelihood", "linear_acceleration_likelihood", "angular_speed_likelihood",
               "angular_acceleration_likelihood", "distance_to_nearest_object_likelihood",
               "collision_indication_likelihood", "time_to_collision_likelihood", "distance_to_road_edge_likelihood",
               "offroad_indication_likelihood", "traffic_light_violation_likelihood")
RATES = ("simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate")


def _jax_results():
  from decompgail_jax.metrics.evaluate import evaluate_rollouts
  from decompgail_jax.metrics.io import match_rollouts
  from decompgail_jax.metrics.scene_builder import metric_scene

  _, _, parsed, merged = oc.case_data()
  ids = [str(s) for s in merged["scenario_id"]]
  scenes, rollouts = [], []
  for row, sid in enumerate(ids):
    scene = metric_scene(parsed[sid])
    scenes.append(scene)
    rollouts.append(match_rollouts(merged, row, scene.agent_id, scene.agent_mask, sid))
  return evaluate_rollouts(scenes, rollouts, "2025", scenario_ids=ids, batch_size=len(ids))["scenarios"]


@pytest.fixture(scope="module")
def both():
  official = oc.official_results("2025")  # skips when .venv-wosac cannot be created
  return official, _jax_results()


@pytest.mark.parametrize("base, kind", oc.CASES)
def test_jax_matches_official(both, base, kind):
  official, jax_res = both
  sid = oc.case_id(base, kind)
  o, j = official[sid], jax_res[sid]
  assert j["metametric"] == pytest.approx(o["metametric"], abs=1e-4)
  for k in LIKELIHOODS:
    assert j[k] == pytest.approx(o[k], abs=5e-4), k
  for k in ("average_displacement_error", "min_average_displacement_error"):
    assert j[k] == pytest.approx(o[k], abs=1e-4), k
  for k in RATES:
    assert np.float32(j[k]) == np.float32(o[k]), k


def test_cases_exercise_every_failure_kind(both):
  """The comparison is only meaningful if the official numbers show collisions, off-road and red lights."""
  official, _ = both
  adv = [official[oc.case_id(b, "adversarial")] for b in ("a", "b")]
  for k in RATES:
    assert all(m[k] > 0 for m in adv), k
