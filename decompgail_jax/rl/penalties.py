"""Discriminator gradient penalties (paper appendix B): WGAN-GP, R1, R2, each with weight 1.

`d_fn` maps discriminator inputs x [B, ...] (here: the agent-step input features the
discriminator embeds) to logits [B, ...]; the penalty is on the gradient of sum(d_fn(x)) w.r.t. x,
per sample (row), which equals the per-sample gradient because rows do not interact in `d_fn`
for the toy checks and is the standard batched estimator otherwise.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def _grad_sq_norm(d_fn: Callable, x: jnp.ndarray) -> jnp.ndarray:
  g = jax.grad(lambda z: jnp.sum(d_fn(z)))(x)
  return jnp.sum(g.reshape(g.shape[0], -1) ** 2, axis=-1)


def r1_penalty(d_fn: Callable, x_real: jnp.ndarray) -> jnp.ndarray:
  """R1 (Mescheder et al. 2018): 0.5 * E_real ||grad_x D(x)||^2."""
  return 0.5 * jnp.mean(_grad_sq_norm(d_fn, x_real))


def r2_penalty(d_fn: Callable, x_fake: jnp.ndarray) -> jnp.ndarray:
  """R2: 0.5 * E_policy ||grad_x D(x)||^2."""
  return 0.5 * jnp.mean(_grad_sq_norm(d_fn, x_fake))


def wgan_gp(d_fn: Callable, x_real: jnp.ndarray, x_fake: jnp.ndarray, key: jax.Array) -> jnp.ndarray:
  """WGAN-GP (Gulrajani et al. 2017): E (||grad D(x_hat)|| - 1)^2 at x_hat = e x_real + (1-e) x_fake."""
  eps = jax.random.uniform(key, (x_real.shape[0],) + (1,) * (x_real.ndim - 1))
  x_hat = eps * x_real + (1.0 - eps) * x_fake
  norm = jnp.sqrt(_grad_sq_norm(d_fn, x_hat) + 1e-12)
  return jnp.mean((norm - 1.0) ** 2)


def gradient_penalty(kind: str, d_fn: Callable, x_real: jnp.ndarray, x_fake: jnp.ndarray, key: jax.Array) -> jnp.ndarray:
  if kind == "none":
    return jnp.zeros((), jnp.float32)
  if kind == "r1":
    return r1_penalty(d_fn, x_real)
  if kind == "r2":
    return r2_penalty(d_fn, x_fake)
  if kind == "wgan_gp":
    return wgan_gp(d_fn, x_real, x_fake, key)
  raise ValueError(f"gradient penalty {kind!r} not in ('none', 'r1', 'r2', 'wgan_gp')")
