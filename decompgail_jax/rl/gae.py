"""Generalised advantage estimation as a reverse `lax.scan` over token steps."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(rewards: jnp.ndarray, values: jnp.ndarray, last_value: jnp.ndarray, valid: jnp.ndarray,
        gamma: float = 0.99, lam: float = 0.95, terminal_at_end: bool = True) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Advantages and returns, time on the LAST axis.

  rewards, values: [..., T]; last_value: [...] (the value after the last step, ignored when
  `terminal_at_end`: the 8 s WOSAC episode ends there); valid: bool [..., T] (an invalid step is an
  episode end: it contributes no advantage and cuts the bootstrap of the step before it).
  Returns (advantages, returns) [..., T], zero where invalid.
  """
  valid = valid.astype(jnp.float32)
  r = jnp.moveaxis(rewards, -1, 0)
  v = jnp.moveaxis(values, -1, 0)
  m = jnp.moveaxis(valid, -1, 0)
  boot = jnp.zeros_like(last_value) if terminal_at_end else last_value
  next_values = jnp.concatenate([v[1:], boot[None]], 0)
  next_valid = jnp.concatenate([m[1:], jnp.ones_like(m[:1]) * (0.0 if terminal_at_end else 1.0)], 0)

  def step(carry, x):
    r_t, v_t, nv_t, m_t, nm_t = x
    delta = r_t + gamma * nv_t * nm_t - v_t
    adv = delta + gamma * lam * nm_t * carry
    adv = adv * m_t
    return adv, adv

  _, adv = jax.lax.scan(step, jnp.zeros_like(r[0]), (r, v, next_values, m, next_valid), reverse=True)
  ret = (adv + v) * m
  return jnp.moveaxis(adv, 0, -1), jnp.moveaxis(ret, 0, -1)
