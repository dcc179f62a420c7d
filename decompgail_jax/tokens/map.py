"""Map-token features: each 3-point map piece encoded directly in its own frame, or (CAT-K
compatibility, `model.map_tokens = "templates"`) as the nearest of SMART's map templates.

Decision (issue 5): instead of SMART's 1024-template map vocabulary (argmin over templates, then
an embedding of the template), the model feeds the piece's own 3 points, expressed in the frame of
(point 0, map_theta), as 6 numbers through an MLP. Reasons: no quantisation error (a template
only approximates the piece), no second vocabulary file to build, version and hash, and it is just as
SE(2)-invariant (a local-frame shape). Cost is the same order: SMART also runs its MLP over the
1024 templates every forward, we run it over the M pieces once per scene (the map encoder runs
once per scene).
"""
from __future__ import annotations

import flax.struct
import jax.numpy as jnp

from decompgail_jax.tokens.agent import to_local
from decompgail_jax.tokens.map_templates import SAMPLE_POINTS, TEMPLATE_DIM

MAP_FEATURE_DIM = 6
NUM_POINT_TYPES, NUM_POLYGON_TYPES, NUM_LIGHT_TYPES = 10, 4, 5


@flax.struct.dataclass
class MapTokens:
  """Map tokens of one scene (M = max_map_tokens).

  pos: f32 [M, 2]      point 0 of the piece (global frame): the token's position.
  theta: f32 [M]       heading of the first segment: the token's orientation.
  shape: f32 [M, 6]    the 3 points in the token's own frame (x0, y0, x1, y1, x2, y2); with templates,
                       f32 [M, 22]: the matched template's 11 points (`map_templates`).
  point_type: i32 [M] (0-9), pl_type: i32 [M] (0-3), light: i32 [M] (0-4).
  mask: bool [M]       real token, not padding.
  """
  pos: jnp.ndarray
  theta: jnp.ndarray
  shape: jnp.ndarray
  point_type: jnp.ndarray
  pl_type: jnp.ndarray
  light: jnp.ndarray
  mask: jnp.ndarray


def piece_shape(map_pos, map_theta):
  """f32 [..., 6]: the 3 points [..., 3, 2] in the frame of (point 0, map_theta [...])."""
  local = to_local(map_pos, map_pos[..., :1, :], map_theta[..., None])
  return local.reshape(local.shape[:-2] + (MAP_FEATURE_DIM,))


def template_index(shape, templates):
  """i32 [M]: for each piece's 3 local points (shape [M, 6]) the template (templates f32 [N, 11, 2])
  whose points 0, 5 and 10 are nearest, by summed squared distance (CAT-K's `tokenize_map`)."""
  sample = templates[:, jnp.asarray(SAMPLE_POINTS)]  # [N, 3, 2]
  d = jnp.sum((sample[None] - shape.reshape(shape.shape[0], 1, 3, 2)) ** 2, (-2, -1))
  return jnp.argmin(d, -1).astype(jnp.int32)


def map_tokens(scene, templates=None) -> MapTokens:
  """Map tokens from a `Scene` (unbatched; vmap over scenes). Padding shapes are zeroed.

  templates: f32 [N, 11, 2] (`VocabTable.map_templates`) or None; given, each piece's shape is its
  matched template's 22 numbers."""
  mask = scene.map_mask
  pos = scene.map_pos.astype(jnp.float32)
  theta = scene.map_theta.astype(jnp.float32)
  shape = piece_shape(pos, theta)
  if templates is not None:
    shape = templates[template_index(shape, templates)].reshape(shape.shape[0], TEMPLATE_DIM)
  shape = jnp.where(mask[:, None], shape, 0.0)
  return MapTokens(pos=pos[:, 0], theta=theta, shape=shape,
                   point_type=jnp.clip(scene.map_type, 0, NUM_POINT_TYPES - 1).astype(jnp.int32),
                   pl_type=jnp.clip(scene.map_pl_type, 0, NUM_POLYGON_TYPES - 1).astype(jnp.int32),
                   light=jnp.clip(scene.map_light, 0, NUM_LIGHT_TYPES - 1).astype(jnp.int32), mask=mask)
