"""Histogram and Bernoulli log-likelihood estimators (estimators.py of the official code), in float32.

Quirks kept (wosac.md 4 and 8.2-8.3): the edges are float32 `min + k * delta` with the last edge = max
(as `tf.linspace` computes them, not `jnp.linspace`); values are clipped to [min, max] with NaN kept;
bins are half-open with the last bin closed and NaN falls in the LAST bin (searchsorted-right
semantics); every sim sample (NaN included) counts in the normaliser; the probabilities go through a
log-softmax of their logs, as `tfp.distributions.Categorical(probs=...)` does.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.metrics.config import FeatureConfig


def histogram_edges(min_val: float, max_val: float, num_bins: int) -> np.ndarray:
  """float32 [num_bins + 1]: the bin edges exactly as `tf.linspace(min, max, n + 1)` gives them in float32."""
  lo, hi = np.float32(min_val), np.float32(max_val)
  delta = (hi - lo) / np.float32(num_bins)
  inner = lo + np.arange(1, num_bins, dtype=np.float32) * delta
  return np.concatenate([[lo], inner, [hi]]).astype(np.float32)


def bin_index(values: jax.Array, cfg: FeatureConfig) -> jax.Array:
  """int32 [...]: the histogram bin of every value (after clipping); NaN goes to the last bin."""
  edges = histogram_edges(cfg.min_val, cfg.max_val, cfg.num_bins)
  v = jnp.clip(values.astype(jnp.float32), np.float32(cfg.min_val), np.float32(cfg.max_val))
  # searchsorted(edges, v, 'right') - 1 clipped to [0, n-1] == #{inner edges e : not (v < e)};
  # `not (v < e)` is True for NaN, so NaN lands in bin n-1 like TF's binary search.
  inner = jnp.asarray(edges[1:-1])
  return jnp.sum(~(v[..., None] < inner), axis=-1).astype(jnp.int32)


def log_probs_from_counts(counts: jax.Array, pseudocount: float) -> jax.Array:
  """f32 [..., n]: log-probabilities of a Categorical(probs=counts + pseudocount), normalised."""
  probs = counts.astype(jnp.float32) + np.float32(pseudocount)
  return jax.nn.log_softmax(jnp.log(probs), axis=-1)


def histogram_log_likelihood(cfg: FeatureConfig, log_values: jax.Array, sim_values: jax.Array) -> jax.Array:
  """Per-object histogram log-likelihoods with independent timesteps.

  Args:
    log_values: f32 [K, T_log] log samples per object.
    sim_values: f32 [K, N_sim] pooled sim samples per object (rollouts x steps; NaNs included).
  Returns:
    f32 [K, T_log]: log p_sim(bin(log value)) per object.
  """
  n = cfg.num_bins
  sim_bins = bin_index(sim_values, cfg)
  counts = jnp.sum(jax.nn.one_hot(sim_bins, n, dtype=jnp.float32), axis=-2)  # [K, n]
  logp = log_probs_from_counts(counts, cfg.pseudocount)
  log_bins = bin_index(log_values, cfg)
  return jnp.take_along_axis(logp, log_bins, axis=-1)


def bernoulli_log_likelihood(cfg: FeatureConfig, log_values: jax.Array, sim_values: jax.Array) -> jax.Array:
  """Per-object Bernoulli log-likelihoods (a 2-bin histogram on [-0.5, 1.5]).

  Args:
    log_values: bool [K] one log indicator per object.
    sim_values: bool [R, K] one indicator per rollout and object.
  Returns:
    f32 [K]: log((count_sim(log value) + a) / (R + 2a)).
  """
  return histogram_log_likelihood(cfg, log_values.astype(jnp.float32)[:, None],
                                  jnp.swapaxes(sim_values, 0, 1).astype(jnp.float32))[:, 0]


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
  """f32 []: sum(values where mask) / sum(mask) (NaN when the mask is empty, as the official code)."""
  m = mask.astype(jnp.float32)
  return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.sum(m)
