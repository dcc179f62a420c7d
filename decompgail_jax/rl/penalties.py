"""Discriminator gradient penalties (paper appendix B): WGAN-GP, R1, R2, each with weight 1.

`d_fn` maps discriminator inputs x [B, F] (here: one row per agent step, its continuous inputs,
`discriminator.continuous_inputs`) to logits [B]. The penalty is on the gradient of sum(d_fn(x))
w.r.t. x, one norm per row: the per-sample gradient when rows do not interact (the toy checks),
the standard batched estimator otherwise. Means run over valid rows only (valid bool [B]), so
padding neither adds to nor dilutes the penalty; no valid row gives 0.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def masked_mean(v: jnp.ndarray, valid: jnp.ndarray | None) -> jnp.ndarray:
  """Mean of v [B] over valid [B] (None: all rows); 0 when nothing is valid."""
  if valid is None:
    return jnp.mean(v)
  # where, not multiply: a padded row's value may be inf / NaN and must not leak.
  return jnp.sum(jnp.where(valid, v, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def grad_sq_norms(d_fn: Callable, x: jnp.ndarray) -> jnp.ndarray:
  """||d sum(d_fn(x)) / d x_b||^2 per row: x [B, ...] -> f32 [B]."""
  g = jax.grad(lambda z: jnp.sum(d_fn(z)))(x)
  return jnp.sum(g.reshape(g.shape[0], -1) ** 2, axis=-1)


def mix_rows(x_real: jnp.ndarray, x_fake: jnp.ndarray, key: jax.Array) -> jnp.ndarray:
  """WGAN-GP's interpolates e x_real + (1 - e) x_fake, e ~ U[0, 1) per row: x [B, ...] -> [B, ...]."""
  eps = jax.random.uniform(key, (x_real.shape[0],) + (1,) * (x_real.ndim - 1))
  return eps * x_real + (1.0 - eps) * x_fake


def r1_penalty(d_fn: Callable, x_real: jnp.ndarray, valid=None) -> jnp.ndarray:
  """R1 (Mescheder et al. 2018): 0.5 * E_real ||grad_x D(x)||^2 over the valid rows."""
  return 0.5 * masked_mean(grad_sq_norms(d_fn, x_real), valid)


def r2_penalty(d_fn: Callable, x_fake: jnp.ndarray, valid=None) -> jnp.ndarray:
  """R2: 0.5 * E_policy ||grad_x D(x)||^2 over the valid rows."""
  return 0.5 * masked_mean(grad_sq_norms(d_fn, x_fake), valid)


def wgan_gp(d_fn: Callable, x_real: jnp.ndarray, x_fake: jnp.ndarray, key: jax.Array, valid=None,
            mix: Callable = mix_rows) -> jnp.ndarray:
  """WGAN-GP (Gulrajani et al. 2017): E (||grad D(x_hat)|| - 1)^2 over the valid rows, at
  x_hat = mix(x_real, x_fake, key) (default: `mix_rows`)."""
  x_hat = mix(x_real, x_fake, key)
  norm = jnp.sqrt(grad_sq_norms(d_fn, x_hat) + 1e-12)  # + 1e-12: sqrt's derivative at a zero gradient
  return masked_mean((norm - 1.0) ** 2, valid)


def gradient_penalty(kind: str, d_fn: Callable, x_real: jnp.ndarray, x_fake: jnp.ndarray, key: jax.Array,
                     valid=None, mix: Callable = mix_rows) -> jnp.ndarray:
  """`kind` in ('none', 'r1', 'r2', 'wgan_gp') on rows x_real, x_fake [B, ...], valid bool [B] or None."""
  if kind == "none":
    return jnp.zeros((), jnp.float32)
  if kind == "r1":
    return r1_penalty(d_fn, x_real, valid)
  if kind == "r2":
    return r2_penalty(d_fn, x_fake, valid)
  if kind == "wgan_gp":
    return wgan_gp(d_fn, x_real, x_fake, key, valid, mix)
  raise ValueError(f"gradient penalty {kind!r} not in ('none', 'r1', 'r2', 'wgan_gp')")
