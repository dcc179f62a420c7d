"""Whole-scene WOSAC metrics: official golden numbers, log replay, constant velocity, padding
invariance, batch == per scene, pruned == exact searches, sharded == single device, and bin/evaluate."""
import json

import jax
import numpy as np
import pytest

from decompgail_jax.data import tfrecord
from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.metrics import evaluate as ev
from decompgail_jax.metrics import io as mio
from decompgail_jax.metrics import wosac
from decompgail_jax.metrics.scenes import scene_for_metrics
from decompgail_jax.official import scenes as S
from decompgail_jax.submission import save_rollouts_npz
from decompgail_jax.errors import UserError

# Official waymo-open-dataset 1.6.7 (TF 2.21, .venv-wosac) on S.make_scenario(syn-i) with S.adversarial(32).
OFFICIAL_ADV = {
    "syn-0": dict(angular_acceleration_likelihood=0.8972487449645996, angular_speed_likelihood=0.6187719106674194,
                  average_displacement_error=2.1712839603424072, collision_indication_likelihood=0.7835103273391724,
                  distance_to_nearest_object_likelihood=0.25050535798072815,
                  distance_to_road_edge_likelihood=0.6836664080619812, linear_acceleration_likelihood=0.9662078619003296,
                  linear_speed_likelihood=0.907096266746521, metametric=0.7897196412086487,
                  min_average_displacement_error=0.0, offroad_indication_likelihood=0.8777880668640137,
                  simulated_collision_rate=0.203125, simulated_offroad_rate=0.1015625,
                  simulated_traffic_light_violation_rate=0.046875, time_to_collision_likelihood=0.9822559952735901,
                  traffic_light_violation_likelihood=0.9493865370750427),
    "syn-1": dict(angular_acceleration_likelihood=0.9746203422546387, angular_speed_likelihood=0.6293384432792664,
                  average_displacement_error=2.15311861038208, collision_indication_likelihood=0.7835103273391724,
                  distance_to_nearest_object_likelihood=0.24356219172477722,
                  distance_to_road_edge_likelihood=0.6824050545692444, linear_acceleration_likelihood=0.9662078619003296,
                  linear_speed_likelihood=0.907096266746521, metametric=0.7934513688087463,
                  min_average_displacement_error=0.0, offroad_indication_likelihood=0.8777880668640137,
                  simulated_collision_rate=0.203125, simulated_offroad_rate=0.1015625,
                  simulated_traffic_light_violation_rate=0.046875, time_to_collision_likelihood=0.9831781983375549,
                  traffic_light_violation_likelihood=0.9493865370750427),
}
NO_EVENT = 32.001 / 32.002  # Bernoulli likelihood with no event in log and sim (0.99996877 official).


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  d = tmp_path_factory.mktemp("metrics")
  protos = [S.make_scenario(f"syn-{i}", seed=i, origin=(1000.0 * i + 3000, -2000.0), rotation=0.3 * i) for i in range(2)]
  path = str(d / "s.tfrecord")
  tfrecord.write_tfrecord(path, [p.SerializeToString() for p in protos])
  scs = [parse_scenario(p) for p in protos]
  scenes = [scene_for_metrics(sc) for sc in scs]
  ids = [sc.scenario_id for sc in scs]

  def matched(layout):
    ix = mio.index_by_scenario(layout)
    return [mio.match_rollouts(layout, ix[i], np.asarray(s.agent_id), np.asarray(s.agent_mask), i)
            for i, s in zip(ids, scenes)]
  adv = S.adversarial(scs, 32)
  npz = str(d / "adv.npz")
  save_rollouts_npz(npz, adv)
  return dict(dir=d, path=path, npz=npz, scs=scs, scenes=scenes, ids=ids, matched=matched, adv=matched(adv),
              log=matched(S.log_replay(scs, 32)), cv=matched(S.constant_velocity(scs, 32)))


@pytest.fixture(scope="module")
def adv_result(world):
  return ev.evaluate_rollouts(world["scenes"], world["adv"], "2025", scenario_ids=world["ids"], batch_size=2)


def _close(a, b, atol=2e-6):
  for k in wosac.METRIC_FIELDS:
    assert a[k] == pytest.approx(b[k], abs=atol), k


def test_matches_official_golden(adv_result):
  for sid, want in OFFICIAL_ADV.items():
    _close(adv_result["scenarios"][sid], want, atol=1e-6)
  # The rates are exact fractions of 32 x 4 evaluated objects.
  assert adv_result["scenarios"]["syn-0"]["simulated_collision_rate"] == 26 / 128


def test_aggregate_and_buckets(adv_result):
  agg, b = adv_result["aggregate"], adv_result["buckets"]
  sc = adv_result["scenarios"]
  assert agg["metametric"] == pytest.approx((sc["syn-0"]["metametric"] + sc["syn-1"]["metametric"]) / 2, abs=1e-7)
  # interactive = (0.1 dist + 0.25 coll + 0.1 TTC) / 0.45.
  want = (0.1 * agg["distance_to_nearest_object_likelihood"] + 0.25 * agg["collision_indication_likelihood"]
          + 0.1 * agg["time_to_collision_likelihood"]) / 0.45
  assert b["interactive_metrics"] == pytest.approx(want, abs=1e-6)
  assert b["realism_meta_metric"] == agg["metametric"] and b["min_ade"] == agg["min_average_displacement_error"]
  assert set(b) == set(wosac.BUCKET_FIELDS)


def test_log_replay_and_constant_velocity(world, adv_result):
  log = ev.evaluate_rollouts(world["scenes"], world["log"], "2025", scenario_ids=world["ids"], batch_size=2)
  for m in log["scenarios"].values():
    assert m["average_displacement_error"] == 0.0 and m["min_average_displacement_error"] == 0.0
    assert m["simulated_collision_rate"] == m["simulated_offroad_rate"] == m["simulated_traffic_light_violation_rate"] == 0
    for k in ("collision_indication_likelihood", "offroad_indication_likelihood", "traffic_light_violation_likelihood"):
      assert m[k] == pytest.approx(NO_EVENT, abs=2e-7)
    assert m["linear_speed_likelihood"] > 0.95 and m["metametric"] > adv_result["scenarios"]["syn-0"]["metametric"]
  cv = ev.evaluate_rollouts(world["scenes"], world["cv"], "2025", scenario_ids=world["ids"], batch_size=2)
  for m in cv["scenarios"].values():
    # Identical rollouts: minADE (min over rollouts of the object mean) == ADE (mean over everything).
    assert m["average_displacement_error"] > 0.1
    assert m["min_average_displacement_error"] == pytest.approx(m["average_displacement_error"], rel=1e-6)


def test_padding_batch_and_exact_search_invariance(world, adv_result):
  # One scene alone, exact brute-force searches, much more padding (agents, edges, lanes, signals).
  s = ev.fit_scene(world["scenes"][1], 24, 512, 512, 5)
  r = ev.fit_rollouts(world["adv"][1], 24)
  out = ev.evaluate_rollouts([s], [r], "2025", scenario_ids=["syn-1"], batch_size=1, prune=False)
  _close(out["scenarios"]["syn-1"], adv_result["scenarios"]["syn-1"], atol=1e-6)


def test_sharded_equals_single_device(world, adv_result):
  assert len(jax.devices()) == 8
  from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
  sizes = [ev.real_sizes(s) for s in world["scenes"]]
  A = ev.bucket(max(z["agents"] for z in sizes), 8)
  E, N = ev.bucket(max(z["edge"] for z in sizes), 16), ev.bucket(max(z["lane"] for z in sizes), 16)
  scenes = [ev.fit_scene(world["scenes"][i % 2], A, E, N, 1) for i in range(8)]
  rolls = [ev.fit_rollouts(world["adv"][i % 2], A) for i in range(8)]
  sb = jax.tree.map(lambda *a: np.stack(a), *scenes)
  rb = jax.tree.map(lambda *a: np.stack(a), *rolls)
  mesh = Mesh(np.asarray(jax.devices()), ("data",))
  put = lambda t: jax.device_put(t, NamedSharding(mesh, P("data")))
  fn = ev.make_batch_fn(wosac_config(), 4, ev.SearchConfig(prune=True, max_lane_len=64))
  out, cert = fn(put(sb), put(rb))
  assert bool(np.all(cert))
  for i in range(8):
    got = {k: float(out[k][i]) for k in wosac.METRIC_FIELDS}
    _close(got, adv_result["scenarios"][f"syn-{i % 2}"], atol=1e-6)


def wosac_config():
  from decompgail_jax.metrics.config import load_config
  return load_config("2025")


def test_match_rollouts_errors(world):
  lay = dict(S.adversarial(world["scs"][:1], 2))
  s = world["scenes"][0]
  lay["object_id"] = lay["object_id"].copy()
  lay["object_id"][0, 0] = 999999
  with pytest.raises(UserError, match="syn-0"):
    mio.match_rollouts(lay, 0, np.asarray(s.agent_id), np.asarray(s.agent_mask), "syn-0")


def test_cli_evaluate(world, tmp_path, capsys, adv_result):
  from decompgail_jax.cli import evaluate as cli
  out = tmp_path / "o.json"
  assert cli.main(["--scenarios", world["path"], "--rollouts", world["npz"], "--json", str(out), "--batch-size", "2"]) == 0
  d = json.loads(out.read_text())
  assert set(d) == {"scenarios", "aggregate", "buckets", "num_rollouts"} and d["num_rollouts"] == 32
  _close(d["scenarios"]["syn-0"], adv_result["scenarios"]["syn-0"], atol=1e-7)
  # A scenario without rollouts is a one-line error naming it.
  lay = dict(S.adversarial(world["scs"][:1], 32))
  npz1 = str(tmp_path / "one.npz")
  save_rollouts_npz(npz1, lay)
  with pytest.raises(UserError, match="syn-1"):
    cli.main(["--scenarios", world["path"], "--rollouts", npz1, "--json", str(out)])
