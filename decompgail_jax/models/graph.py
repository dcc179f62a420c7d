"""Fixed-size neighbour sets chosen by distance, and the relative-pose features of their edges.

Replaces the reference's radius graphs (smart_catk.md 6.2-6.3, 13) with top-k nearest sources
within the radius, masked, so every shape is static. Relative features are "source minus target
in the target's heading frame": [distance, signed angle of the offset, wrapped heading difference]
(plus the step difference for temporal edges), so everything downstream is SE(2)-invariant.
"""
from __future__ import annotations

import jax.numpy as jnp

from decompgail_jax.tokens.agent import wrap_angle
from decompgail_jax.topk import top_k


def rel_pose(src_pos, src_head, dst_pos, dst_head):
  """[..., 3]: [|p_s - p_d|, angle of (p_s - p_d) from u(theta_d), wrap(theta_s - theta_d)].

  The angle of a zero offset (a standing agent's motion and temporal edges, coincident map pieces)
  is 0: atan2 of signed zeros would give pi for headings in (-pi, -pi/2) and 0 otherwise, which
  breaks rotation invariance; CAT-K's torch sum gives 0 there too."""
  d = src_pos - dst_pos
  c, s = jnp.cos(dst_head), jnp.sin(dst_head)
  along = c * d[..., 0] + s * d[..., 1]
  across = c * d[..., 1] - s * d[..., 0]
  dist = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
  moved = dist > 0
  angle = jnp.arctan2(jnp.where(moved, across, 0.0), jnp.where(moved, along, 1.0))
  return jnp.stack([dist, angle, wrap_angle(src_head - dst_head)], -1)


def nearest(dst_pos, src_pos, allowed, k: int, radius: float):
  """The k nearest allowed sources within `radius` of each target.

  dst_pos [..., 2]; src_pos [N, 2] (or broadcastable to [..., N, 2]); allowed bool [..., N].
  Returns (idx i32 [..., k'], mask bool [..., k']), k' = min(k, N); ties go to the lower index.
  """
  n = src_pos.shape[-2]
  k = min(k, n)
  d2 = jnp.sum((src_pos - dst_pos[..., None, :]) ** 2, -1)
  ok = allowed & (d2 <= radius * radius)
  neg, idx = top_k(jnp.where(ok, -d2, -jnp.inf), k)
  return idx, jnp.isfinite(neg)
