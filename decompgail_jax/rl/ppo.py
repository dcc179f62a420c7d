"""PPO losses: clipped surrogate, value loss, diagnostics. All means are over valid entries."""
from __future__ import annotations

import jax.numpy as jnp


def masked_mean(x: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  mask = mask.astype(jnp.float32)
  return jnp.sum(x * mask) / jnp.maximum(mask.sum(), 1.0)


def normalize_advantages(adv: jnp.ndarray, mask: jnp.ndarray, eps: float = 1e-8) -> jnp.ndarray:
  mu = masked_mean(adv, mask)
  sd = jnp.sqrt(masked_mean((adv - mu) ** 2, mask))
  return jnp.where(mask, (adv - mu) / (sd + eps), 0.0)


def clipped_surrogate(logp: jnp.ndarray, logp_old: jnp.ndarray, adv: jnp.ndarray, mask: jnp.ndarray,
                      clip: float = 0.2) -> tuple[jnp.ndarray, dict]:
  """-E[min(rho A, clip(rho, 1-eps, 1+eps) A)] with rho = exp(logp - logp_old); all [...]."""
  ratio = jnp.exp(logp - logp_old)
  unclipped = ratio * adv
  clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv
  loss = -masked_mean(jnp.minimum(unclipped, clipped), mask)
  clip_frac = masked_mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32), mask)
  # The low-variance estimator of KL(old || new): E[(rho - 1) - log rho].
  approx_kl = masked_mean((ratio - 1.0) - (logp - logp_old), mask)
  return loss, {"clip_fraction": clip_frac, "approx_kl": approx_kl, "ratio_mean": masked_mean(ratio, mask)}


def value_loss(values: jnp.ndarray, returns: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  return masked_mean((values - returns) ** 2, mask)
