"""Golden numbers and properties for rewards, social rewards, GAE, PPO and gradient penalties."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.rl import gae as gae_lib
from decompgail_jax.rl import penalties, ppo, rewards


def _logit(p):
  return float(np.log(p / (1 - p)))


def test_agent_reward_hand_computed():
  # One agent, one step, S = 0.5, two neighbours with I = 0.8 and 0.2 at d = 0 and 2.5 m.
  # w = 10 exp(-d / 2.5) = (10, 10 e^-1) = (10, 3.678794)
  # r = -log(1 - 0.5) - 10 log(1 - 0.8) - 3.678794 log(1 - 0.2)
  #   = 0.693147 + 10 * 1.609438 + 3.678794 * 0.223144 = 0.693147 + 16.094379 + 0.820901 = 17.608427
  scene = jnp.array([[_logit(0.5)]])
  inter = jnp.array([[[_logit(0.8), _logit(0.2)]]])
  dist = jnp.array([[[0.0, 2.5]]])
  mask = jnp.ones((1, 1, 2), bool)
  w = rewards.pair_weights(dist, mask, "decay", 10.0, 2.5)
  np.testing.assert_allclose(w, [[[10.0, 3.678794]]], rtol=1e-6)
  r = rewards.agent_reward(scene, inter, w, jnp.ones((1, 1), bool))
  np.testing.assert_allclose(r, [[17.608427]], rtol=1e-5)
  # Mean weighting: w = (0.5, 0.5): r = 0.693147 + 0.5 * 1.609438 + 0.5 * 0.223144 = 1.609438
  w_mean = rewards.pair_weights(dist, mask, "mean", 10.0, 2.5)
  np.testing.assert_allclose(rewards.agent_reward(scene, inter, w_mean, jnp.ones((1, 1), bool)), [[1.609438]], rtol=1e-5)
  # Without scene realism only the interaction terms remain; without interaction only log 2.
  np.testing.assert_allclose(rewards.agent_reward(None, inter, w, jnp.ones((1, 1), bool)), [[16.915280]], rtol=1e-5)
  np.testing.assert_allclose(rewards.agent_reward(scene, None, None, jnp.ones((1, 1), bool)), [[0.693147]], rtol=1e-5)


def test_reward_masks_padding_and_is_finite_at_extremes():
  scene = jnp.array([[1e4, -1e4]])  # S -> 1 (would be -log(0)) and S -> 0
  r = rewards.agent_reward(scene, None, None, jnp.array([[True, False]]))
  assert np.isfinite(np.asarray(r)).all()
  np.testing.assert_allclose(r, [[1e4, 0.0]])
  # Padded neighbour pairs get zero weight in every mode.
  for mode in ("decay", "mean"):
    w = rewards.pair_weights(jnp.zeros((1, 3)), jnp.array([[True, False, True]]), mode, 10.0, 2.5)
    assert float(w[0, 1]) == 0.0


def test_social_reward_hand_computed():
  # Three agents, one step. r = (1, 2, 4). Agent 0's neighbours: 1 (d=0) and 2 (d=2.5), agent 1's: 0 (d=5),
  # agent 2 has none. lambda = 1 * exp(-d / 2.5):
  # rS_0 = 1 + 1*2 + e^-1 * 4 = 3 + 1.471518 = 4.471518 ; rS_1 = 2 + e^-2 * 1 = 2.135335 ; rS_2 = 4
  r = jnp.array([[1.0], [2.0], [4.0]])
  idx = jnp.array([[[1, 2]], [[0, 0]], [[0, 0]]])
  mask = jnp.array([[[True, True]], [[True, False]], [[False, False]]])
  dist = jnp.array([[[0.0, 2.5]], [[5.0, 0.0]], [[0.0, 0.0]]])
  lam = rewards.pair_weights(dist, mask, "decay", 1.0, 2.5)
  np.testing.assert_allclose(rewards.social_reward(r, lam, idx)[:, 0], [4.471518, 2.135335, 4.0], rtol=1e-6)
  # "none" = no neighbourhood reward; "mean": rS_0 = 1 + (2 + 4) / 2 = 4.
  lam0 = rewards.pair_weights(dist, mask, "none", 1.0, 2.5)
  np.testing.assert_allclose(rewards.social_reward(r, lam0, idx)[:, 0], [1.0, 2.0, 4.0])
  lamm = rewards.pair_weights(dist, mask, "mean", 1.0, 2.5)
  np.testing.assert_allclose(rewards.social_reward(r, lamm, idx)[:, 0], [4.0, 3.0, 4.0])


def test_discriminator_bce_hand_computed():
  # Expert S = 0.8, policy S = 0.4: -log 0.8 - log 0.6 = 0.223144 + 0.510826 = 0.733969
  es, ps = jnp.array([[_logit(0.8)]]), jnp.array([[_logit(0.4)]])
  v = jnp.ones((1, 1), bool)
  loss, aux = rewards.discriminator_bce(es, ps, None, None, None, None, v, v)
  np.testing.assert_allclose(loss, 0.733969, rtol=1e-5)
  # Add one interaction pair with w = 2: expert I = 0.5, policy I = 0.5: 2 * (log 2 + log 2) = 2.772589
  ei = pi = jnp.array([[[0.0]]])
  w = jnp.array([[[2.0]]])
  loss, aux = rewards.discriminator_bce(es, ps, ei, pi, w, w, v, v)
  np.testing.assert_allclose(aux["inter_loss"], 2.772589, rtol=1e-5)
  np.testing.assert_allclose(loss, 0.733969 + 2.772589, rtol=1e-5)


def _gae_numpy(r, v, valid, gamma, lam):
  T = r.shape[-1]
  adv = np.zeros_like(r)
  last = 0.0
  for t in reversed(range(T)):
    nv = v[t + 1] if t + 1 < T else 0.0
    nm = valid[t + 1] if t + 1 < T else 0.0
    delta = r[t] + gamma * nv * nm - v[t]
    last = delta + gamma * lam * nm * last
    last *= valid[t]
    adv[t] = last
  return adv, (adv + v) * valid


def test_gae_matches_numpy_loop():
  rng = np.random.default_rng(0)
  r = rng.normal(size=(5, 16)).astype(np.float32)
  v = rng.normal(size=(5, 16)).astype(np.float32)
  valid = np.ones((5, 16), np.float32)
  valid[1, 9:] = 0  # an agent whose episode ends early
  valid[2, :] = 0   # a padded agent
  adv, ret = gae_lib.gae(jnp.asarray(r), jnp.asarray(v), jnp.zeros(5), jnp.asarray(valid > 0), 0.99, 0.95)
  for i in range(5):
    a_ref, g_ref = _gae_numpy(r[i], v[i], valid[i], 0.99, 0.95)
    np.testing.assert_allclose(adv[i], a_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret[i], g_ref, rtol=1e-5, atol=1e-5)
  assert float(jnp.abs(adv[2]).sum()) == 0.0


def test_gae_single_step_golden():
  # T = 2, gamma = 0.5, lambda = 0.5, r = (1, 2), v = (0.5, 1):
  # delta_1 = 2 - 1 = 1 (terminal), A_1 = 1; delta_0 = 1 + 0.5 * 1 - 0.5 = 1, A_0 = 1 + 0.25 * 1 = 1.25
  adv, ret = gae_lib.gae(jnp.array([1.0, 2.0]), jnp.array([0.5, 1.0]), jnp.array(0.0), jnp.array([True, True]), 0.5, 0.5)
  np.testing.assert_allclose(adv, [1.25, 1.0])
  np.testing.assert_allclose(ret, [1.75, 2.0])


def test_ppo_clipping_boundaries():
  m = jnp.ones(4, bool)
  logp_old = jnp.zeros(4)
  # ratios 1.3 (beyond +clip), 1.1 (inside), 0.7 (beyond -clip), 0.9 (inside), advantage +1 for all
  logp = jnp.log(jnp.array([1.3, 1.1, 0.7, 0.9]))
  adv = jnp.ones(4)
  loss, aux = ppo.clipped_surrogate(logp, logp_old, adv, m, 0.2)
  # min(rho A, clip(rho) A) = (1.2, 1.1, 0.7, 0.9): mean 0.975
  np.testing.assert_allclose(loss, -0.975, rtol=1e-6)
  np.testing.assert_allclose(aux["clip_fraction"], 0.5)
  # With negative advantages: min(-rho, -clip(rho)) = (-1.3, -1.1, -0.8, -0.9): mean -1.025
  loss, _ = ppo.clipped_surrogate(logp, logp_old, -adv, m, 0.2)
  np.testing.assert_allclose(loss, 1.025, rtol=1e-6)
  # The gradient vanishes beyond the clip in the direction the advantage pushes.
  g = jax.grad(lambda lp: ppo.clipped_surrogate(lp, logp_old, adv, m, 0.2)[0])(logp)
  assert float(g[0]) == 0.0 and float(g[1]) != 0.0
  # Masked entries do not count.
  loss_m, _ = ppo.clipped_surrogate(logp, logp_old, adv, jnp.array([True, True, False, False]), 0.2)
  np.testing.assert_allclose(loss_m, -(1.2 + 1.1) / 2, rtol=1e-6)


def _toy_d(params):
  def d(x):  # a small nonlinear discriminator on rows of x [B, 3]
    return jnp.tanh(x @ params["w1"]) @ params["w2"]
  return d


def _fd_grad_sq(d, x, eps=1e-3):
  x = np.asarray(x, np.float64)
  out = []
  for b in range(x.shape[0]):
    g = []
    for k in range(x.shape[1]):
      xp, xm = x.copy(), x.copy()
      xp[b, k] += eps
      xm[b, k] -= eps
      g.append((float(d(jnp.asarray(xp, jnp.float32))[b]) - float(d(jnp.asarray(xm, jnp.float32))[b])) / (2 * eps))
    out.append(np.sum(np.square(g)))
  return np.asarray(out)


@pytest.mark.parametrize("kind", ["r1", "r2", "wgan_gp"])
def test_gradient_penalties_match_finite_differences(kind):
  rng = np.random.default_rng(1)
  params = {"w1": jnp.asarray(rng.normal(size=(3, 5)), jnp.float32), "w2": jnp.asarray(rng.normal(size=(5,)), jnp.float32)}
  d = _toy_d(params)
  x_real = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
  x_fake = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
  key = jax.random.key(0)
  got = float(penalties.gradient_penalty(kind, d, x_real, x_fake, key))
  if kind == "r1":
    want = 0.5 * _fd_grad_sq(d, x_real).mean()
  elif kind == "r2":
    want = 0.5 * _fd_grad_sq(d, x_fake).mean()
  else:
    e = np.asarray(jax.random.uniform(key, (4, 1)))
    x_hat = e * np.asarray(x_real) + (1 - e) * np.asarray(x_fake)
    want = np.mean((np.sqrt(_fd_grad_sq(d, x_hat)) - 1.0) ** 2)
  np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-5)
  assert float(penalties.gradient_penalty("none", d, x_real, x_fake, key)) == 0.0
