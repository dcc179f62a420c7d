"""BC loss and metrics: golden numbers for label-smoothed CE, accuracy, top-k and masking."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.train import bc
from decompgail_jax.train.task import TokenPredictions


def test_label_smoothed_ce_golden():
  # One entry, V = 2, logits (0, 0): log-softmax = (-ln 2, -ln 2); any smoothed target sums to 1,
  # so CE = ln 2 whatever the smoothing.
  pred = TokenPredictions(logits=jnp.zeros((1, 2)), targets=jnp.array([1]), mask=jnp.array([True]))
  s = bc.token_stats(pred, 0.1, topk=1)
  np.testing.assert_allclose(float(s["loss_sum"]), math.log(2), rtol=1e-6)
  # V = 3, logits (ln 1, ln 2, ln 1) -> p = (1/4, 1/2, 1/4). Target 1 with smoothing 0.1:
  # q = (0.9 one-hot + 0.1/3) = (1/30, 0.9 + 1/30, 1/30);
  # CE = -(1/30 ln 1/4 + (0.9+1/30) ln 1/2 + 1/30 ln 1/4) = (2/30) 2 ln 2 + (28/30) ln 2 = (32/30) ln 2.
  pred = TokenPredictions(logits=jnp.log(jnp.array([[1.0, 2.0, 1.0]])), targets=jnp.array([1]),
                          mask=jnp.array([True]))
  s = bc.token_stats(pred, 0.1, topk=1)
  np.testing.assert_allclose(float(s["loss_sum"]), 32 / 30 * math.log(2), rtol=1e-6)
  assert float(s["correct"]) == 1.0
  # Without smoothing it is the plain CE = -ln 1/2.
  s0 = bc.token_stats(pred, 0.0, topk=1)
  np.testing.assert_allclose(float(s0["loss_sum"]), math.log(2), rtol=1e-6)


def test_mask_mean_accuracy_topk():
  logits = jnp.array([[5.0, 4.0, 3.0, 2.0]] * 3)
  # targets: 0 (rank 0), 2 (rank 2), 3 (rank 3, but masked out)
  pred = TokenPredictions(logits=logits, targets=jnp.array([0, 2, 3]), mask=jnp.array([True, True, False]))
  s = bc.token_stats(pred, 0.0, topk=3)
  assert float(s["count"]) == 2.0
  assert float(s["correct"]) == 1.0        # only the first
  assert float(s["topk_correct"]) == 2.0   # ranks 0 and 2 are < 3
  m = bc.stats_to_metrics(s)
  log_z = float(jnp.log(jnp.sum(jnp.exp(logits[0]))))
  # mean CE over the two valid entries: ((log_z - 5) + (log_z - 3)) / 2
  np.testing.assert_allclose(float(m["loss"]), log_z - 4.0, rtol=1e-6)
  np.testing.assert_allclose(float(m["accuracy"]), 0.5)
  # A masked entry with garbage logits changes nothing.
  bad = logits.at[2].set(jnp.array([1e30, -1e30, 7.0, 0.0]))
  s2 = bc.token_stats(TokenPredictions(logits=bad, targets=pred.targets, mask=pred.mask), 0.0, topk=3)
  np.testing.assert_allclose(float(s2["loss_sum"]), float(s["loss_sum"]), rtol=1e-6)


def test_empty_mask_gives_zero_not_nan():
  pred = TokenPredictions(logits=jnp.zeros((2, 4)), targets=jnp.zeros(2, jnp.int32), mask=jnp.zeros(2, bool))
  m = bc.stats_to_metrics(bc.token_stats(pred, 0.1, topk=2))
  assert float(m["loss"]) == 0.0 and float(m["num_tokens"]) == 0.0


@pytest.mark.parametrize("warmup", [0, 2])
def test_schedule_values(warmup):
  from decompgail_jax.train import optim
  c = optim.OptimConfig(learning_rate=1.0, min_lr_ratio=0.1, warmup_steps=warmup, num_updates=10 + warmup)
  f = optim.make_schedule(c)
  # cosine part: r + (1 - r)(1 + cos(pi s / 10)) / 2 with r = 0.1; s = 5 -> 0.1 + 0.9 * 0.5 = 0.55
  np.testing.assert_allclose(float(f(warmup + 0)), 1.0, rtol=1e-6)
  np.testing.assert_allclose(float(f(warmup + 5)), 0.55, rtol=1e-6)
  np.testing.assert_allclose(float(f(warmup + 10)), 0.1, rtol=1e-6)
  if warmup:
    np.testing.assert_allclose(float(f(1)), 0.5, rtol=1e-6)   # linear 0 -> 1 over 2 updates
