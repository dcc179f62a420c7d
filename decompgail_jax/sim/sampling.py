"""Token sampling with explicit keys, and log-probs under the SAME distribution the sample came from.

Two policies (`RolloutConfig.distribution`):
  'full':  softmax(logits / T) over the whole vocabulary;
  'top_k': softmax over the k largest of logits / T, renormalised; other tokens have probability 0
           (log-prob -inf). The top-k set is `lax.top_k`'s (ties go to the lower index; computed by
           `decompgail_jax.topk.top_k`), the same set in `sample` and `log_prob`, so
           log_prob(logits, sample(logits)) is exact.
Each agent draws with its own key `fold_in(key, agent index)`, so a sample does not depend on how
many (padding) agents share the call.

`closest_among_top_k` is CAT-K's closed-loop training choice ('closest_top_k'): deterministic,
given the log's next pose.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.topk import top_k


def _scaled(logits, cfg: RolloutConfig):
  return logits.astype(jnp.float32) / cfg.temperature


def _use_top_k(cfg: RolloutConfig, vocab: int) -> bool:
  return cfg.distribution == "top_k" and cfg.top_k < vocab


def sample(logits, key, cfg: RolloutConfig):
  """Samples one token per row of logits f32 [A, V] with key (a scalar key).

  Returns (idx i32 [A], log_prob f32 [A]) with log_prob under the configured distribution.
  """
  A, V = logits.shape
  x = _scaled(logits, cfg)
  keys = jax.vmap(lambda a: jax.random.fold_in(key, a))(jnp.arange(A))
  if _use_top_k(cfg, V):
    vals, ids = top_k(x, cfg.top_k)  # [A, k]
    j = jax.vmap(jax.random.categorical)(keys, vals)
    idx = jnp.take_along_axis(ids, j[:, None], -1)[:, 0]
    lp = jnp.take_along_axis(jax.nn.log_softmax(vals, -1), j[:, None], -1)[:, 0]
  else:
    idx = jax.vmap(jax.random.categorical)(keys, x)
    lp = jnp.take_along_axis(jax.nn.log_softmax(x, -1), idx[:, None], -1)[:, 0]
  return idx.astype(jnp.int32), lp


def log_prob(logits, idx, cfg: RolloutConfig):
  """log pi(idx) f32 [...] for logits f32 [..., V] and tokens idx i32 [...] (-inf outside the top k).

  Differentiable in the logits (for policy-gradient losses over a teacher-forced forward).
  """
  V = logits.shape[-1]
  x = _scaled(logits, cfg)
  if not _use_top_k(cfg, V):
    return jnp.take_along_axis(jax.nn.log_softmax(x, -1), idx[..., None], -1)[..., 0]
  vals, ids = top_k(x, cfg.top_k)
  hit = ids == idx[..., None]
  lp = jnp.sum(jnp.where(hit, jax.nn.log_softmax(vals, -1), 0.0), -1)
  return jnp.where(hit.any(-1), lp, -jnp.inf)


def closest_among_top_k(logits, k: int, table: agent_tok.VocabTable, agent_type, pos, heading, tgt_pos, tgt_head,
                        tgt_valid):
  """CAT-K's "closest among top-K" (smart_catk.md 7.2): per agent, among the k most likely tokens
  (logits f32 [A, V]) the one whose end box, placed at (pos [A, 2], heading [A]), is nearest (mean
  corner distance) the box at the log's next pose (tgt_pos [A, 2], tgt_head [A]); the most likely
  token where that pose is not valid (tgt_valid bool [A]).

  Returns (idx i32 [A], log_prob f32 [A] under the full softmax)."""
  _, ids = top_k(logits.astype(jnp.float32), min(k, logits.shape[-1]))  # [A, k], most likely first
  size = table.box_size[agent_type]  # [A, 2]
  cand = jnp.take_along_axis(table.end_box[agent_type], ids[:, :, None, None], 1)  # [A, k, 4, 2]
  # In the start pose's frame, as the tokenizer matches (rigid, so equal to placing the tokens).
  rel = agent_tok.to_local(tgt_pos, pos, heading)
  tgt_box = agent_tok.box_corners(rel, agent_tok.wrap_angle(tgt_head - heading), size)  # [A, 4, 2]
  d = agent_tok.mean_corner_dist(cand, tgt_box[:, None])  # [A, k]
  j = jnp.where(tgt_valid, jnp.argmin(d, -1), 0)
  idx = jnp.take_along_axis(ids, j[:, None], -1)[:, 0]
  lp = jnp.take_along_axis(jax.nn.log_softmax(logits.astype(jnp.float32), -1), idx[:, None], -1)[:, 0]
  return idx.astype(jnp.int32), lp
