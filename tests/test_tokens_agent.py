"""Agent tokenization in JAX: matching, re-anchoring, back-extrapolation, detokenization, BC targets."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.tokens import agent as ta
from decompgail_jax.tokens import vocab as tv
from decompgail_jax.tokens.config import tokens_config


def _smooth_logs(n, rng):
  """n smooth vehicle logs [n, 91]: speed 3-15 m/s, gentle constant yaw rate, far from the origin."""
  t = np.arange(91) * 0.1
  v = rng.uniform(3, 15, (n, 1))
  w = rng.uniform(-0.1, 0.1, (n, 1))
  h0 = rng.uniform(-np.pi, np.pi, (n, 1))
  head = h0 + w * t
  dx = np.cumsum(np.concatenate([np.zeros((n, 1)), v * np.cos(head[:, :-1]) * 0.1], 1), 1)
  dy = np.cumsum(np.concatenate([np.zeros((n, 1)), v * np.sin(head[:, :-1]) * 0.1], 1), 1)
  xy = np.stack([dx + 3000.0, dy - 1200.0], -1).astype(np.float32)
  vel = np.stack([v * np.cos(head), v * np.sin(head)], -1).astype(np.float32)
  return xy, ta.wrap_angle(jnp.asarray(head, jnp.float32)), vel


@pytest.fixture(scope="module")
def data():
  xy, head, vel = _smooth_logs(6, np.random.default_rng(0))
  cfg = tokens_config()
  cfg.vocab_size = 256
  cfg.min_valid_steps = 30
  segs = tv.collect_segments(xy, np.asarray(head), np.ones((6, 91), bool), np.zeros(6, int), cfg)
  vocab = tv.build_vocab(segs, cfg)  # the logs' own snippets are in the pool (as training data are)
  return xy, head, vel, ta.vocab_table(vocab)


@pytest.fixture(scope="module")
def tokenize():
  return jax.jit(ta.tokenize_agents)


def test_round_trip_small_corner_error(data, tokenize):
  xy, head, vel, table = data
  valid = jnp.ones((6, 91), bool)
  tok = tokenize(xy, head, valid, vel, jnp.zeros(6, jnp.int32), table)
  assert bool(tok.valid.all())
  assert float(tok.corner_err.mean()) < 0.05 and float(tok.corner_err.max()) < 0.2
  # detokenizing tokens 2..17 from the tokenized step-10 pose reproduces the chain exactly ...
  p, h = ta.detokenize_sequence(table, jnp.zeros(6, jnp.int32), tok.idx[:, 2:], tok.pos[:, 1], tok.heading[:, 1])
  np.testing.assert_allclose(np.asarray(p[:, 4::5]), np.asarray(tok.pos[:, 2:]), atol=2e-3)
  # ... and stays close to the 10 Hz log at every step (canonical-box corner error)
  size = table.box_size[0]
  err = ta.mean_corner_dist(ta.box_corners(p, h, size), ta.box_corners(jnp.asarray(xy[:, 11:]), head[:, 11:], size))
  assert float(err.mean()) < 0.1 and float(err.max()) < 0.4


def test_match_token_golden():
  # two tokens: stand still, and 2 m straight ahead; canonical box 4.8 x 2.0
  traj = np.zeros((3, 2, 6, 3), np.float32)
  traj[:, 1, :, 0] = np.linspace(0, 2, 6)
  table = ta.vocab_table_from_np(traj, np.array([[4.8, 2.0], [1.0, 1.0], [2.0, 1.0]]))
  # start at (10, 5) facing +y; the target 1.8 m further along +y: token 1, corner distance 0.2
  idx, d = ta.match_token(table.end_box[0], table.box_size[0], jnp.array([10.0, 5.0]), jnp.float32(np.pi / 2),
                          jnp.array([10.0, 6.8]), jnp.float32(np.pi / 2))
  assert int(idx) == 1
  np.testing.assert_allclose(float(d), 0.2, atol=1e-5)
  p, h = ta.apply_token(table, jnp.int32(0), jnp.int32(1), jnp.array([10.0, 5.0]), jnp.float32(np.pi / 2))
  np.testing.assert_allclose(np.asarray(p), [10.0, 7.0], atol=1e-5)


def test_back_extrapolation_and_reanchoring(data, tokenize):
  xy, head, vel, table = data
  valid = np.ones((6, 91), bool)
  valid[0, :7] = False  # first seen at step 7 -> extrapolated back to step 5
  valid[1, :10] = False  # first seen at step 10 -> back to 5 (n = 5)
  valid[2, 40:43] = False  # a gap: tokens 7 (35->40), 8 (40->45) invalid; 9 re-anchors on the raw step 45
  valid = jnp.asarray(valid)
  xy_e, h_e, v_e = ta.extrapolate_back(jnp.asarray(xy[0]), head[0], valid[0], jnp.asarray(vel[0]))
  assert bool(v_e[5:].all()) and not bool(v_e[:5].any())
  np.testing.assert_allclose(np.asarray(xy_e[5]), xy[0, 7] - 2 * 0.1 * vel[0, 7], atol=1e-3)
  tok = tokenize(xy, head, valid, vel, jnp.zeros(6, jnp.int32), table)
  tv_ = np.asarray(tok.valid)
  assert not tv_[0, 0] and tv_[0, 1:].all()
  assert not tv_[1, 0] and tv_[1, 1:].all()
  assert tv_[2, :7].all() and not tv_[2, 7] and not tv_[2, 8] and tv_[2, 9:].all()
  # invalid tokens are zero-filled; the token after the gap starts from the raw step-45 pose
  assert float(jnp.abs(tok.pos[2, 7:9]).max()) == 0.0
  idx, _ = ta.match_token(table.end_box[0], table.box_size[0], jnp.asarray(xy[2, 45]), head[2, 45],
                          jnp.asarray(xy[2, 50]), head[2, 50])
  assert int(tok.idx[2, 9]) == int(idx)


def test_clean_heading_propagates_flips():
  h = jnp.array([0.0, 0.1, 3.2, 3.2, 0.2], jnp.float32)
  v = jnp.ones(5, bool)
  # 0.1 -> 3.2 jumps 3.1 rad: copied (0.1); 3.2 vs 0.1 again: copied; 0.2 vs 0.1: kept
  np.testing.assert_allclose(np.asarray(ta.clean_heading(h, v, 1.5)), [0.0, 0.1, 0.1, 0.1, 0.2])


def test_recovery_targets_match_teacher_forced_tokens(data, tokenize):
  xy, head, vel, table = data
  valid = jnp.ones((6, 91), bool)
  tok = tokenize(xy, head, valid, vel, jnp.zeros(6, jnp.int32), table)
  tgt, mask = jax.jit(ta.recovery_targets)(table, tok.agent_type, tok.pos, tok.heading, tok.valid,
                                          tok.gt_pos_raw, tok.gt_head_raw, tok.gt_valid_raw)
  m = np.asarray(mask)
  assert not m[:, 0].any() and not m[:, 17].any() and m[:, 1:17].all()
  # with teacher forcing the recovery target at k is the tokenized token k+1
  np.testing.assert_array_equal(np.asarray(tgt)[:, 1:17], np.asarray(tok.idx)[:, 2:18])


# ------------------------------------------------------------------------------------------------
# Gap filling (smart_catk.md 2.1).

GARBAGE = 7.0  # stored at invalid steps: must survive where no gap is filled


def _gap_tracks():
  """4 agents x 91 steps: 0 a 3-step gap (steps 20-22) across +-pi, 1 leading / trailing invalid steps
  around a 1-step gap, 2 padding (never valid), 3 a single valid step (50)."""
  A, T = 4, 91
  t = np.arange(T, dtype=np.float32)
  xy = np.stack([2.0 * t, -t], -1)[None].repeat(A, 0).astype(np.float32)
  vel = np.stack([20.0 + t, 0.5 * t], -1)[None].repeat(A, 0).astype(np.float32)
  heading = np.zeros((A, T), np.float32)
  valid = np.ones((A, T), bool)
  heading[0, 19], heading[0, 23] = 3.0, -3.0
  valid[0, 20:23] = False
  valid[1, :5] = valid[1, 80:] = False
  valid[1, 40] = False
  valid[2] = False
  valid[3] = False
  valid[3, 50] = True
  xy[~valid], vel[~valid], heading[~valid] = GARBAGE, GARBAGE, GARBAGE
  return xy, heading, vel, valid


def test_fill_gaps_golden():
  xy, heading, vel, valid = _gap_tracks()
  fx, fh, fv, fvalid = jax.tree.map(np.asarray, jax.jit(ta.fill_gaps)(xy, heading, vel, valid))
  # agent 0: steps 19 -> 23 are 4 steps apart, so weights 1/4, 2/4, 3/4 at steps 20, 21, 22
  w = np.array([0.25, 0.5, 0.75], np.float32)
  np.testing.assert_allclose(fx[0, 20:23], xy[0, 19] + w[:, None] * (xy[0, 23] - xy[0, 19]), atol=1e-5)
  np.testing.assert_allclose(fx[0, 20:23], [[40.0, -20.0], [42.0, -21.0], [44.0, -22.0]], atol=1e-5)
  np.testing.assert_allclose(fv[0, 20:23], [[40.0, 10.0], [41.0, 10.5], [42.0, 11.0]], atol=1e-5)
  # heading 3.0 -> -3.0 along the short arc (+0.2832 rad through pi, not -6 rad through 0):
  # 3.0708, pi (= -pi wrapped), 3.2124 - 2 pi = -3.0708
  short = 2 * np.pi - 6.0
  want = np.array([3.0 + short / 4, 3.0 + short / 2, 3.0 + 3 * short / 4 - 2 * np.pi])
  np.testing.assert_allclose(np.asarray(ta.wrap_angle(jnp.asarray(fh[0, 20:23] - want))), 0.0, atol=1e-5)
  assert np.abs(fh[0, 20:23]).min() > 3.0  # never through 0
  assert fvalid[0].all()
  # agent 1: the one-step gap is the mean of its neighbours; leading / trailing steps stay as stored
  np.testing.assert_allclose(fx[1, 40], [80.0, -40.0], atol=1e-5)
  assert fvalid[1, 5:80].all() and not fvalid[1, :5].any() and not fvalid[1, 80:].any()
  for a in (fx, fv, fh):
    assert (a[1, :5] == GARBAGE).all() and (a[1, 80:] == GARBAGE).all()
  # padding and a single valid step: nothing to fill, everything unchanged
  for got, src in ((fx, xy), (fh, heading), (fv, vel), (fvalid, valid)):
    np.testing.assert_array_equal(got[2:], src[2:])
  # valid steps are never changed
  np.testing.assert_array_equal(fx[valid], xy[valid])
  np.testing.assert_array_equal(fh[valid], heading[valid])


def _log_scene(xy, head, vel, valid):
  from decompgail_jax.data.scene import Scene, dummy_scene
  n = xy.shape[0]
  d = {k: np.array(v) for k, v in dummy_scene(np.random.default_rng(1), n, 8, num_real_agents=n).to_dict().items()}
  d["agent_xyz"][..., :2] = np.where(valid[..., None], xy, 0.0)  # WOMD stores invalid steps as 0
  d["agent_heading"] = np.where(valid, np.asarray(head), 0.0).astype(np.float32)
  d["agent_vel"] = np.where(valid[..., None], vel, 0.0).astype(np.float32)
  d["agent_valid"] = valid
  d["agent_type"][:] = 0
  return Scene.from_dict(d)


def test_tokenize_scene_fills_mid_track_gaps(data):
  xy, head, vel, table = data
  full = np.ones((6, 91), bool)
  gappy = full.copy()
  gappy[2, 40:53] = False  # 13 steps: tokens 7..10 would have been invalid
  gappy[4, 61:64] = False
  gappy[5, :12], gappy[5, 77:] = False, False  # late start, early end: not a gap
  tok = jax.jit(ta.tokenize_scene)
  ref = jax.tree.map(np.asarray, tok(_log_scene(xy, head, vel, full), table))
  got = jax.tree.map(np.asarray, tok(_log_scene(xy, head, vel, gappy), table))
  assert ref.valid.all() and got.valid[:5].all()
  # agent 5: first seen at 12 (back-extrapolated to 10), last at 76: tokens 2 (10->15) .. 14 (70->75)
  np.testing.assert_array_equal(got.valid[5], (np.arange(18) >= 2) & (np.arange(18) <= 14))
  # over the filled gaps the tokens follow the interpolated track: the log within tokenization error
  d = np.linalg.norm(got.pos[:5] - ref.pos[:5], axis=-1)
  assert d.max() < 0.5 and np.median(d) < 0.05, (d.max(), np.median(d))
  np.testing.assert_array_equal(got.idx[[0, 1, 3]], ref.idx[[0, 1, 3]])  # agents without gaps: identical
  assert (got.idx[2, :7] == ref.idx[2, :7]).all()  # before the gap: identical
