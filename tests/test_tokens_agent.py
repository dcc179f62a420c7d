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
