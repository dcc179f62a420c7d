"""Agent and social rewards from the decomposed discriminator (paper section 4.2, Algorithm 1).

Shapes: `...` are leading dims (batch, rollouts), A agents, T token steps, K neighbour slots of a
fixed-size neighbour set (`nbr_index` [..., A, T, K] indexes agents, `nbr_mask` marks real pairs).
Scores arrive as logits: S = sigmoid(scene_logit), I = sigmoid(inter_logit), so every log term is
a log-sigmoid (never log(0)):  -log(1 - sigmoid(x)) = softplus(x),  log(sigmoid(x)) = -softplus(-x).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

WEIGHTINGS = ("decay", "mean", "none")


def pair_weights(dist: jnp.ndarray, mask: jnp.ndarray, mode: str, alpha: float, beta: float) -> jnp.ndarray:
  """Per-pair weights [..., K] over the last axis.

  decay: alpha * exp(-d / beta) (the paper's w_ij and lambda_ij); mean: 1 / |N_i| over real pairs
  (the "mean" ablations); none: 0 (the "w/o" ablations). Padded pairs always get 0.
  """
  mask = mask.astype(jnp.float32)
  if mode == "decay":
    w = alpha * jnp.exp(-dist / beta)
  elif mode == "mean":
    w = jnp.ones_like(dist) / jnp.maximum(mask.sum(-1, keepdims=True), 1.0)
  elif mode == "none":
    w = jnp.zeros_like(dist)
  else:
    raise ValueError(f"pair weighting {mode!r} not in {WEIGHTINGS}")
  return w * mask


def agent_reward(scene_logit: jnp.ndarray | None, inter_logit: jnp.ndarray | None, w: jnp.ndarray | None,
                 valid: jnp.ndarray) -> jnp.ndarray:
  """r_t^i = -log(1 - S_t^i) - sum_j w_ij log(1 - I_t^ij), zero where the agent step is invalid.

  scene_logit: [..., A, T] or None (w/o scene realism); inter_logit, w: [..., A, T, K] or None
  (w/o interaction realism); valid: bool [..., A, T]. Returns [..., A, T].
  """
  r = jnp.zeros(valid.shape, jnp.float32)
  if scene_logit is not None:
    r = r + jax.nn.softplus(scene_logit)
  if inter_logit is not None:
    r = r + jnp.sum(w * jax.nn.softplus(inter_logit), axis=-1)
  return jnp.where(valid, r, 0.0)


def gather_neighbours(x: jnp.ndarray, nbr_index: jnp.ndarray) -> jnp.ndarray:
  """x [..., A, T] gathered at nbr_index [..., A, T, K] (agent indices) -> [..., A, T, K]."""
  # Move the agent axis next to T so one take_along_axis over A does it.
  lead = x.shape[:-2]
  A, T = x.shape[-2:]
  K = nbr_index.shape[-1]
  xt = jnp.swapaxes(x, -1, -2)  # [..., T, A]
  idx = jnp.swapaxes(nbr_index, -2, -3).reshape(lead + (T, A * K))  # [..., T, A*K]
  g = jnp.take_along_axis(xt, jnp.clip(idx, 0, A - 1), axis=-1).reshape(lead + (T, A, K))
  return jnp.swapaxes(g, -2, -3)  # [..., A, T, K]


def social_reward(r: jnp.ndarray, lam: jnp.ndarray, nbr_index: jnp.ndarray) -> jnp.ndarray:
  """r_t^{S_i} = r_t^i + sum_j lambda_ij r_t^j. r [..., A, T]; lam, nbr_index [..., A, T, K]."""
  return r + jnp.sum(lam * gather_neighbours(r, nbr_index), axis=-1)


def discriminator_bce(expert_scene: jnp.ndarray | None, policy_scene: jnp.ndarray | None,
                      expert_inter: jnp.ndarray | None, policy_inter: jnp.ndarray | None,
                      w_expert: jnp.ndarray | None, w_policy: jnp.ndarray | None,
                      valid_expert: jnp.ndarray, valid_policy: jnp.ndarray) -> tuple[jnp.ndarray, dict]:
  """The decomposed discriminator's BCE (to minimise): expert labelled 1, policy labelled 0.

  -E_E[log S + sum_j w log I] - E_pi[log(1 - S) + sum_j w log(1 - I)], each expectation a mean
  over valid agent steps. Logits as in `agent_reward`; valid_*: bool [..., A, T].
  """
  def mean(x, v):
    v = v.astype(jnp.float32)
    return jnp.sum(x * v) / jnp.maximum(v.sum(), 1.0)

  loss, aux = 0.0, {}
  if expert_scene is not None:
    ls = mean(jax.nn.softplus(-expert_scene), valid_expert) + mean(jax.nn.softplus(policy_scene), valid_policy)
    loss, aux["scene_loss"] = loss + ls, ls
  if expert_inter is not None:
    li = (mean(jnp.sum(w_expert * jax.nn.softplus(-expert_inter), -1), valid_expert)
          + mean(jnp.sum(w_policy * jax.nn.softplus(policy_inter), -1), valid_policy))
    loss, aux["inter_loss"] = loss + li, li
  return jnp.asarray(loss, jnp.float32), aux
