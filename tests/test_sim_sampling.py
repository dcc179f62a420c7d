"""Token sampling: the sample's log-prob is under the distribution it came from (top-k or full softmax)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.sim import sampling
from decompgail_jax.sim.config import RolloutConfig, rollout_config

# One row of 6 logits; top-3 is {1, 4, 3} (logits 3, 2, 1). With temperature 0.5 the top-3 probabilities
# are softmax([6, 4, 2]) = [0.8668, 0.1173, 0.0159] and log p(1) = 6 - log(e^6 + e^4 + e^2) = -0.14293.
LOGITS = np.array([[0.0, 3.0, -1.0, 1.0, 2.0, -5.0]], np.float32)


def _draw(cfg, n=4000):
  keys = jax.random.split(jax.random.key(0), n)
  x = jnp.asarray(LOGITS)
  idx, lp = jax.jit(jax.vmap(lambda k: sampling.sample(x, k, cfg)))(keys)
  return np.asarray(idx[:, 0]), np.asarray(lp[:, 0])


def test_top_k_samples_and_log_probs():
  cfg = RolloutConfig(top_k=3, temperature=0.5)
  idx, lp = _draw(cfg)
  assert set(np.unique(idx)) <= {1, 3, 4}
  freq = np.array([(idx == i).mean() for i in (1, 4, 3)])
  np.testing.assert_allclose(freq, [0.8668, 0.1173, 0.0159], atol=0.02)  # 4000 draws: sd <= 0.0054
  np.testing.assert_allclose(lp[idx == 1], -0.14293, atol=1e-5)
  # log_prob recomputes exactly the sampler's log-probs, and -inf outside the top k
  lp2 = np.asarray(jax.jit(lambda x, i: sampling.log_prob(x, i, cfg))(jnp.broadcast_to(jnp.asarray(LOGITS[0]), (len(idx), 6)), jnp.asarray(idx)))
  np.testing.assert_allclose(lp2, lp, rtol=1e-6)
  assert np.isneginf(np.asarray(sampling.log_prob(jnp.asarray(LOGITS), jnp.array([0]), cfg)))[0]


def test_full_softmax_samples_and_log_probs():
  cfg = RolloutConfig(distribution="full", temperature=1.0)
  idx, lp = _draw(cfg)
  p = np.exp(LOGITS[0] - LOGITS[0].max())
  p /= p.sum()
  freq = np.bincount(idx, minlength=6) / len(idx)
  np.testing.assert_allclose(freq, p, atol=0.025)
  np.testing.assert_allclose(lp, np.log(p)[idx], rtol=1e-5)
  assert np.isfinite(np.asarray(sampling.log_prob(jnp.asarray(LOGITS), jnp.array([5]), cfg))).all()


def test_samples_do_not_depend_on_padding_rows():
  """Each agent draws with fold_in(key, agent), so extra (padding) rows change nothing."""
  cfg = RolloutConfig(top_k=3)
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=(5, 32)).astype(np.float32))
  f = jax.jit(lambda x, k: sampling.sample(x, k, cfg)[0])
  a = f(x, jax.random.key(3))
  b = f(jnp.concatenate([x, jnp.zeros((7, 32))]), jax.random.key(3))
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b[:5]))


def test_config_defaults_and_checks():
  c = RolloutConfig.from_config(rollout_config())
  assert (c.num_rollouts, c.top_k, c.temperature, c.distribution) == (32, 48, 1.0, "top_k")
  with pytest.raises(ValueError, match="distribution"):
    RolloutConfig(distribution="nucleus")
  with pytest.raises(ValueError, match="unknown rollout config fields"):
    RolloutConfig.from_config({"topk": 3})
