"""PS-GAIL's discriminator as the paper builds it (section 4.2, eq. 3): the policy network with its
action head replaced by a binary classification head (`disc.backbone = "policy"`).

D_t^i = sigmoid(MLP(agent_t^i)), agent_t^i the last agent<->agent features of a copy of the
policy's agent decoder (same ModelConfig, so the BC checkpoint's `agent_decoder` weights load into
it at GAIL start, `init_from_policy`), run teacher-forced over the scored sequence. The decoder's
token and value heads are not part of it; `score_head` is new. Its agent-agent edges are the
discriminator's neighbour set (`discriminator.pair_graph`: disc.k_neighbours nearest within
disc.a2a_radius, runtime limit included), so Figure 3's K = 5 / 10 / all study applies; with
disc.k_neighbours = model.k_agent_agent and the model's radius it is the policy's own graph (tested).
Temporal and map->agent edges are the policy's (model.time_window, k_map_agent, pl2a_radius).

The map encoder is NOT copied: the discriminator reads the policy's map features, which the
caller computes with the policy's map encoder (frozen in fine-tuning, as the paper freezes it;
with `gail.unfreeze_map` the current policy's, under stop_gradient). Output: `DiscOutput` as
PS-GAIL's separate network gives it (scene_logit = D's logit, inter_logit None), logits 0 at
invalid (agent, step) nodes.

  disc = make_discriminator(DiscConfig(kind="ps_gail", backbone="policy"), model_cfg)
  params = init_from_policy(init_params(disc, seed, map_feats, inputs), bc_policy_params)
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.agent_decoder import AgentDecoder, AgentInputs, BlockEdges
from decompgail_jax.models.layers import MLPLayer, edge_pair, gather_standardized, standardize
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.presets import ModelConfig

BACKBONE = "agent_decoder"  # the backbone's name in both parameter trees


class DecoderTrunk(AgentDecoder):
  """The policy's agent decoder without its heads: its parameters are `AgentDecoder`'s minus
  token_head / value_head (setup submodules that are never called get no parameters)."""

  def embed_inputs(self, inp: AgentInputs):
    """Node inputs f32 [A, T, H], the decoder's recipe (motion zeroed where the previous step is invalid).

    Motion and edges come from the discriminator's helpers (same values as the decoder's), whose
    derivatives stay finite at coincident points: gradient penalties differentiate the poses."""
    motion = disc_lib._motion(inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid)
    return self._embed(inp.token_box, motion, inp.agent_type, inp.shape)

  def features(self, map_feats: MapFeatures, inp: AgentInputs, x, pairs: disc_lib.PairGraph):
    """The L blocks (deterministic) from node inputs x [A, T, H] -> last agent-agent features [A, T, H].

    Edges as `AgentDecoder.__call__` builds them, except the agent-agent set, which is `pairs`."""
    c = self.cfg
    T = inp.valid.shape[1]
    pos, head, valid = inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid
    t_nbr, t_rel, t_mask = disc_lib._temporal_edges(pos, head, valid, c.time_window)
    m_idx, m_rel, m_mask = disc_lib._map_edges(map_feats, pos, head, valid, c.k_map_agent, c.pl2a_radius)
    m_pair = edge_pair(gather_standardized(map_feats.feat, m_idx), standardize(self.r_map_emb(m_rel)))
    edges = BlockEdges(t_nbr=t_nbr, r_t=standardize(self.r_t_emb(t_rel)), t_mask=t_mask, m_pair=m_pair,
                       m_mask=m_mask, a_nbr=pairs.idx * T + jnp.arange(T)[None, :, None],
                       r_a=standardize(self.r_a2a_emb(pairs.rel)), a_mask=pairs.mask)
    x, _ = self.blocks(x, None, edges, True)
    return x


def trunk_config(disc_cfg: disc_lib.DiscConfig, model: ModelConfig) -> ModelConfig:
  """The policy's ModelConfig with the agent-agent edge table spanning the discriminator's radius
  (the table range is not a parameter; beyond it distances would be clamped)."""
  return dataclasses.replace(model, a2a_radius=float(disc_cfg.a2a_radius))


class PolicyDiscriminator(nn.Module):
  """PS-GAIL's D on the policy's backbone; the `embed` / `score` / `__call__` API of the other discriminators."""
  cfg: disc_lib.DiscConfig
  model: ModelConfig

  def setup(self):
    self.backbone = DecoderTrunk(trunk_config(self.cfg, self.model), name=BACKBONE)
    self.head = MLPLayer(self.cfg.mlp_width, 1, name="score_head")

  def embed(self, inp: AgentInputs):
    """Node inputs [A, T, H] (what gradient penalties differentiate against)."""
    return self.backbone.embed_inputs(inp)

  def score(self, map_feats: MapFeatures, inp: AgentInputs, x, limit=None) -> disc_lib.DiscOutput:
    """D logits [A, T] from node inputs x [A, T, H]; limit: runtime neighbour cap (`pair_graph`)."""
    c = self.cfg
    pos, head, valid = inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid
    pairs = disc_lib.pair_graph(pos, head, valid, c.k_neighbours, c.a2a_radius, limit)
    feats = self.backbone.features(map_feats, inp, x, pairs)
    logit = jnp.where(valid, self.head(feats)[..., 0], 0.0)  # nothing scored off valid nodes
    return disc_lib.DiscOutput(scene_logit=logit, inter_logit=None, pairs=pairs, embedding=x)

  def __call__(self, map_feats: MapFeatures, inp: AgentInputs, limit=None) -> disc_lib.DiscOutput:
    return self.score(map_feats, inp, self.embed(inp), limit)


def init_from_policy(disc_params: dict, policy_params: dict) -> dict:
  """`disc_params` with its backbone replaced by copies of the policy's `agent_decoder` weights
  (host copies: the GAIL state donates the discriminator's buffers, which must not be the policy's).

  Raises ValueError when a backbone parameter is missing from the policy or has another shape."""
  src = policy_params[BACKBONE]
  got = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(src)[0]}

  def take(path, want):
    k = jax.tree_util.keystr(path)
    if k not in got or tuple(np.shape(got[k])) != tuple(want.shape):
      shape = None if k not in got else tuple(np.shape(got[k]))
      raise ValueError(f"disc.backbone='policy': policy parameter agent_decoder{k} has shape {shape}, "
                       f"the discriminator wants {tuple(want.shape)} (same config.model as the BC run?)")
    return np.array(got[k], dtype=want.dtype, copy=True)

  return {**disc_params, BACKBONE: jax.tree_util.tree_map_with_path(take, disc_params[BACKBONE])}
