"""The evaluation baselines (`pipeline.baseline_futures` / `baseline_rollouts`, `official.scenes.stand_still`):
stand-still holds the step-10 pose, the tokenized log is the log within tokenization error."""
import numpy as np
import pytest

from decompgail_jax.data.scene import CURRENT_INDEX, Scene, dummy_scene
from decompgail_jax.demo import pipeline
from decompgail_jax.models import testing as fixtures

OFFSET = np.array([2500.0, 800.0])
ENDS = {0: 47, 2: 78}  # first invalid step of the tracks that end


def _scene() -> Scene:
  """6 vehicles on gentle arcs far from the origin; two tracks end mid-future, one has a gap; a late one."""
  rng = np.random.default_rng(3)
  d = {k: np.array(v) for k, v in dummy_scene(rng, 8, 16, num_real_agents=6).to_dict().items()}
  d["agent_type"][:] = 0
  t = np.arange(91) * 0.1
  head = rng.uniform(-np.pi, np.pi, (6, 1)) + rng.uniform(-0.1, 0.1, (6, 1)) * t
  step = rng.uniform(2, 12, (6, 1, 1)) * 0.1 * np.stack([np.cos(head), np.sin(head)], -1)
  d["agent_xyz"][:6, :, :2] = OFFSET + rng.uniform(-20, 20, (6, 1, 2)) + np.cumsum(step, 1)
  d["agent_xyz"][:6, :, 2] = 1.0
  d["agent_heading"][:6] = head
  d["agent_vel"][:6] = step / 0.1
  v = d["agent_valid"]
  for a, end in ENDS.items():
    v[a, end:] = False
  v[1, 30:36] = False
  v[3, :4] = False
  d["agent_xyz"][~v], d["agent_heading"][~v], d["agent_vel"][~v] = 0.0, 0.0, 0.0
  return Scene.from_dict(d)


@pytest.fixture(scope="module")
def scene():
  return _scene()


def test_stand_still_holds_the_current_pose(scene):
  (r,) = pipeline.baseline_rollouts([scene], "stand_still", 3)
  assert r.x.shape == (3, 8, 80)
  xyz, head = np.asarray(scene.agent_xyz), np.asarray(scene.agent_heading)
  for got, want in ((r.x, xyz[:, CURRENT_INDEX, 0]), (r.y, xyz[:, CURRENT_INDEX, 1]), (r.z, xyz[:, CURRENT_INDEX, 2]),
                    (r.heading, head[:, CURRENT_INDEX])):
    np.testing.assert_array_equal(got, np.broadcast_to(want[None, :, None], (3, 8, 80)))
  assert np.abs(r.x[0, :6] - xyz[:6, 11:, 0]).max() > 1.0  # the log does move


def test_constant_velocity_and_log_replay_unchanged(scene):
  lr, cv = (pipeline.baseline_futures(scene, k) for k in ("log_replay", "constant_velocity"))
  np.testing.assert_array_equal(lr[..., :3], np.asarray(scene.agent_xyz)[:, 11:])
  v = np.asarray(scene.agent_vel)[:, CURRENT_INDEX]
  # 8 s after step 10: p10 + 8 v
  np.testing.assert_allclose(cv[:, -1, :2], np.asarray(scene.agent_xyz)[:, CURRENT_INDEX, :2] + 8.0 * v, atol=1e-3)
  with pytest.raises(ValueError, match="unknown baseline"):
    pipeline.baseline_futures(scene, "teleport")


def test_tokenized_log_is_the_log_within_tokenization_error(scene):
  table = fixtures.kinematic_table(128, seed=3)
  (r,) = pipeline.baseline_rollouts([scene], "tokenized_log", 2, table)
  np.testing.assert_array_equal(r.x[0], r.x[1])  # deterministic: identical rollouts
  xyz, valid = np.asarray(scene.agent_xyz), np.asarray(scene.agent_valid)
  out = np.stack([r.x[0], r.y[0]], -1)[:6]  # [6, 80, 2]
  err = np.linalg.norm(out - xyz[:6, 11:, :2], axis=-1)
  fut_ok = valid[:6, 11:]
  assert err[fut_ok].max() < 0.6 and err[fut_ok].mean() < 0.2, (err[fut_ok].max(), err[fut_ok].mean())
  assert 0.0 < err[fut_ok].mean()  # tokens, not the log itself
  np.testing.assert_array_equal(r.z[0, :6], 1.0)  # z held at step 10's
  # an ended track follows the log as stored (WOSAC's log replay: it leaves the scene)
  for a, end in ENDS.items():
    np.testing.assert_array_equal(out[a, end - 11:], xyz[a, end:, :2])
  assert np.linalg.norm(out[fut_ok], axis=-1).min() > 2000.0  # never at (0, 0) while the log is valid
  # padding agents stay at the origin
  assert (r.x[:, 6:] == 0).all() and (r.y[:, 6:] == 0).all()
  with pytest.raises(ValueError, match="vocabulary table"):
    pipeline.baseline_futures(scene, "tokenized_log")


def test_official_stand_still_layout():
  pytest.importorskip("waymo_open_dataset")
  from decompgail_jax.official import scenes as S
  scs = S.parse_all([S.make_scenario("a", seed=0)])
  d = S.stand_still(scs, num_rollouts=2)
  sc, idx = scs[0], S.sim_agent_index(scs[0])
  n = len(idx)
  assert d["x"].shape == (1, 2, n, 80) and d["x"].dtype == np.float32
  np.testing.assert_allclose(d["x"][0, :, :, 37], np.broadcast_to(sc.tracks.x[idx, 10], (2, n)), atol=1e-4)
  np.testing.assert_allclose(d["heading"][0, 1, :, -1], sc.tracks.heading[idx, 10], atol=1e-6)
  np.testing.assert_array_equal(d["object_id"][0, :n], sc.tracks.object_id[idx])
