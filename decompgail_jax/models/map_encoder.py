"""Map encoder: map-token embeddings and self-attention over each token's K nearest map tokens.

Runs once per scene (smart_catk.md 6.2, P19); its output is static for a whole rollout.
"""
from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax.numpy as jnp

from decompgail_jax.models.graph import nearest, rel_pose
from decompgail_jax.models.layers import (FourierEmbedding, GraphAttention, MLPEmbedding, emb_init,
                                          gather_standardized, standardize)
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.tokens.map import MAP_FEATURE_DIM, MapTokens
from decompgail_jax.tokens.map_templates import TEMPLATE_DIM


@flax.struct.dataclass
class MapFeatures:
  """Encoded map of one scene: feat f32 [M, H]; pos f32 [M, 2]; theta f32 [M]; mask bool [M]."""
  feat: jnp.ndarray
  pos: jnp.ndarray
  theta: jnp.ndarray
  mask: jnp.ndarray


class MapEncoder(nn.Module):
  cfg: ModelConfig

  @nn.compact
  def __call__(self, tokens: MapTokens, deterministic: bool = True) -> MapFeatures:
    c = self.cfg
    H = c.hidden_dim
    want = TEMPLATE_DIM if c.map_tokens == "templates" else MAP_FEATURE_DIM
    if tokens.shape.shape[-1] != want:
      raise ValueError(f"model.map_tokens={c.map_tokens!r} needs {want} numbers per map token, got "
                       f"{tokens.shape.shape[-1]} (templates come from the vocabulary's map_templates)")
    x = MLPEmbedding(H, c.mlp_embed_width, name="shape_emb")(tokens.shape)
    x = x + nn.Embed(c.num_point_types, H, embedding_init=emb_init, name="point_type_emb")(tokens.point_type)
    x = x + nn.Embed(c.num_polygon_types, H, embedding_init=emb_init, name="pl_type_emb")(tokens.pl_type)
    x = x + nn.Embed(c.num_light_types, H, embedding_init=emb_init, name="light_emb")(tokens.light)
    M = tokens.pos.shape[0]
    allowed = tokens.mask[None, :] & ~jnp.eye(M, dtype=bool)
    nbr, mask = nearest(tokens.pos, tokens.pos, allowed, c.k_map_map, c.pl2pl_radius)
    rel = rel_pose(tokens.pos[nbr], tokens.theta[nbr], tokens.pos[:, None], tokens.theta[:, None])
    r = standardize(FourierEmbedding(H, 3, c.num_freq_bands, c.rel_table(c.pl2pl_radius), name="r_map_map")(rel))
    for l in range(c.num_map_layers):
      x = GraphAttention(H, c.num_heads, c.head_dim, c.dropout, bipartite=False, attention=c.attention,
                         name=f"map_attn_{l}")(
          x, gather_standardized(x, nbr), r, mask, deterministic)
    return MapFeatures(feat=x, pos=tokens.pos, theta=tokens.theta, mask=tokens.mask)
