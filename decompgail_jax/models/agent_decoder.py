"""Agent decoder: L blocks of temporal -> map->agent -> agent<->agent attention, next-token and value heads.

Two entry points share every weight and every formula:
- `__call__`: teacher-forced over T token steps (causal: step t sees steps t-1 .. t-W of its own
  agent, and the map and the other agents at step t only);
- `step`: one new token step from a `DecoderCache` of the W previous steps' per-layer inputs
  (fixed shapes), for rollouts. Cached == recomputed (tested).

Node input (smart_catk.md 6.3): fusion MLP of [per-type token-box embedding ; Fourier(|m|, angle of
m) + type embedding + shape MLP], m the 0.5 s displacement, ZEROED when the previous token is
invalid, so no absolute coordinate ever reaches the model (`model.motion_feature = "catk"` keeps
CAT-K's quirk P1 instead, for its checkpoints).
"""
from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from decompgail_jax.models.graph import nearest, rel_pose
from decompgail_jax.models.layers import (FourierEmbedding, GraphAttention, MLPEmbedding, MLPLayer, edge_pair, emb_init,
                                          gather_standardized, standardize)
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.presets import ModelConfig


@flax.struct.dataclass
class AgentInputs:
  """Teacher-forced decoder inputs, T token steps.

  pos f32 [A, T, 2], heading f32 [A, T]: token end poses (global frame); valid bool [A, T];
  token_box f32 [A, T, 8]: the final canonical box of each token (its embedding input);
  agent_type i32 [A] (0 veh, 1 ped, 2 cyc); shape f32 [A, 3] (length, width, height).
  """
  pos: jnp.ndarray
  heading: jnp.ndarray
  valid: jnp.ndarray
  token_box: jnp.ndarray
  agent_type: jnp.ndarray
  shape: jnp.ndarray


@flax.struct.dataclass
class AgentStepInputs:
  """One new token step: pos f32 [A, 2], heading f32 [A], valid bool [A], token_box f32 [A, 8]."""
  pos: jnp.ndarray
  heading: jnp.ndarray
  valid: jnp.ndarray
  token_box: jnp.ndarray


@flax.struct.dataclass
class DecoderCache:
  """The W = time_window most recent steps (slot 0 = most recent), fixed shapes.

  feats f32 [L, A, W, H]: input of temporal layer l at those steps (layer 0: the node embedding,
  layer l: the output of block l-1); pos f32 [A, W, 2]; heading f32 [A, W]; valid bool [A, W]
  (False for slots before the first step); agent_type i32 [A]; shape f32 [A, 3].
  """
  feats: jnp.ndarray
  pos: jnp.ndarray
  heading: jnp.ndarray
  valid: jnp.ndarray
  agent_type: jnp.ndarray
  shape: jnp.ndarray


@flax.struct.dataclass
class AgentGraph:
  """Neighbour sets of each (agent, step); from `step` the T axis is absent.

  a2a_idx i32 [A, T, Ka] (agent index), a2a_mask bool [A, T, Ka], a2a_rel f32 [A, T, Ka, 3]
  ([distance, signed angle, heading difference], neighbour minus agent, agent's frame);
  map_idx i32 [A, T, Km] (map-token index), map_mask bool [A, T, Km].
  """
  a2a_idx: jnp.ndarray
  a2a_mask: jnp.ndarray
  a2a_rel: jnp.ndarray
  map_idx: jnp.ndarray
  map_mask: jnp.ndarray


@flax.struct.dataclass
class DecoderOutput:
  """Decoder outputs: [A, T, ...] from the teacher-forced call, [A, ...] (no T) from `step`.

  logits f32 [A, T, V]: position t is the distribution of token t+1.
  value f32 [A, T]: value head on the last agent-agent features.
  temp / map / agent f32 [L, A, T, H]: per-block outputs of the temporal, map->agent and
  agent<->agent attention (paper eq. 2a-2c); embedding f32 [A, T, H]: node inputs; graph: AgentGraph.
  """
  logits: jnp.ndarray
  value: jnp.ndarray
  temp: jnp.ndarray
  map: jnp.ndarray
  agent: jnp.ndarray
  embedding: jnp.ndarray
  graph: AgentGraph


def _motion(pos, heading, prev_pos, prev_valid, valid, form: str = "masked"):
  """[..., 2] = [|m|, angle of m from u(heading)], m = pos - prev_pos; 0 when either end is invalid
  ("masked"), or with an invalid previous pose taken as the origin ("catk": CAT-K's zero-filled poses)."""
  if form == "catk":
    prev_pos, ok = jnp.where(prev_valid[..., None], prev_pos, 0.0), valid
  else:
    ok = prev_valid & valid
  f = rel_pose(pos, heading, prev_pos, heading)[..., :2]
  return jnp.where(ok[..., None], f, 0.0)


@flax.struct.dataclass
class BlockEdges:
  """What every decoder block attends over (shared by the L blocks), teacher-forced [A, T, ...] or one step [A, ...].

  t_nbr i32 [A, T, W]: rows of the block input x.reshape(A * T, H) that are each node's W temporal
  sources (teacher forcing), or None when they come from the cache (`step`). r_t / r_a: the
  standardized edge embeddings [..., K, H]; t_mask / m_mask / a_mask bool [..., K]; m_pair: the
  standardized map sources and map edge embeddings as one `edge_pair` [..., Km, 2H] (static over
  the blocks); a_nbr i32 [..., Ka]: rows of x.reshape(-1, H).
  """
  t_nbr: jnp.ndarray | None
  r_t: jnp.ndarray
  t_mask: jnp.ndarray
  m_pair: jnp.ndarray
  m_mask: jnp.ndarray
  a_nbr: jnp.ndarray
  r_a: jnp.ndarray
  a_mask: jnp.ndarray


class DecoderBlock(nn.Module):
  """One block (paper eq. 2a-2c): temporal -> map->agent -> agent<->agent attention.

  (x [..., H], cached [A, W, H] or None, edges, deterministic) -> (x', (x, temp, map, agent)):
  the temporal sources are the cached layer inputs in `step`, else gathered from x by edges.t_nbr.
  """
  cfg: ModelConfig

  @nn.compact
  def __call__(self, x, cached, edges: BlockEdges, deterministic: bool):
    c = self.cfg
    H = c.hidden_dim
    att = lambda bip, n: GraphAttention(H, c.num_heads, c.head_dim, c.dropout, bipartite=bip, attention=c.attention,
                                        name=n)
    t_src = standardize(cached) if edges.t_nbr is None else gather_standardized(x.reshape(-1, H), edges.t_nbr)
    x_in = x
    temp = att(False, "temporal_attn")(x, t_src, edges.r_t, edges.t_mask, deterministic)
    mp = att(True, "map_agent_attn")(temp, edges.m_pair, None, edges.m_mask, deterministic)
    out = att(False, "agent_agent_attn")(mp, gather_standardized(mp.reshape(-1, H), edges.a_nbr), edges.r_a,
                                         edges.a_mask, deterministic)
    return out, (x_in, temp, mp, out)


class AgentDecoder(nn.Module):
  cfg: ModelConfig

  def setup(self):
    c = self.cfg
    H, F, w = c.hidden_dim, c.num_freq_bands, c.mlp_embed_width
    self.token_emb = [MLPEmbedding(H, w, name=f"token_emb_{n}") for n in ("veh", "ped", "cyc")]
    self.type_emb = nn.Embed(c.num_agent_types, H, embedding_init=emb_init, name="type_emb")
    self.shape_emb = MLPLayer(H, H, name="shape_emb")
    self.motion_emb = FourierEmbedding(H, 2, F, name="motion_emb")
    self.fusion = MLPEmbedding(H, w, name="fusion")
    self.r_t_emb = FourierEmbedding(H, 4, F, c.rel_table(c.temporal_max_dist, c.time_window), name="r_temporal")
    self.r_map_emb = FourierEmbedding(H, 3, F, c.rel_table(c.pl2a_radius), name="r_map_agent")
    self.r_a2a_emb = FourierEmbedding(H, 3, F, c.rel_table(c.a2a_radius), name="r_agent_agent")
    # The L identical blocks as one scanned module (params stacked on a leading L axis): traced
    # and compiled once instead of L times; per-layer features come out stacked.
    self.blocks = nn.scan(DecoderBlock, variable_axes={"params": 0}, split_rngs={"params": True, "dropout": True},
                          in_axes=(0, nn.broadcast, nn.broadcast), length=c.num_agent_layers)(c, name="blocks")
    self.head = MLPLayer(H, c.vocab_size, name="token_head")
    self.value_head = MLPLayer(H, 1, name="value_head")

  # -- shared pieces --------------------------------------------------------------------------------
  def _embed(self, token_box, motion, agent_type, shape):
    """Node features [A, ..., H] from token_box [A, ..., 8], motion [A, ..., 2], type [A], shape [A, 3]."""
    extra = token_box.ndim - 2
    bshape = lambda a: a.reshape(a.shape[:1] + (1,) * extra + a.shape[1:])
    t = bshape(agent_type)[..., None]
    tok = sum(jnp.where(t == k, e(token_box), 0.0) for k, e in enumerate(self.token_emb))
    cats = [bshape(self.type_emb(agent_type)), bshape(self.shape_emb(shape))]
    xa = self.motion_emb(motion, [jnp.broadcast_to(cc, motion.shape[:-1] + cc.shape[-1:]) for cc in cats])
    return self.fusion(jnp.concatenate([tok, xa], -1))

  def _map_edges(self, map_feats: MapFeatures, pos, valid):
    """One step: pos [A, 2], valid [A] -> (idx [A, Km], mask [A, Km]), nearest valid map tokens."""
    c = self.cfg
    idx, mask = nearest(pos, map_feats.pos, map_feats.mask[None, :] & valid[:, None], c.k_map_agent, c.pl2a_radius)
    return idx, mask

  def _a2a_edges(self, pos, valid):
    """One step: pos [A, 2], valid [A] -> (idx [A, Ka], mask)."""
    A = pos.shape[0]
    allowed = valid[None, :] & valid[:, None] & ~jnp.eye(A, dtype=bool)
    return nearest(pos, pos, allowed, self.cfg.k_agent_agent, self.cfg.a2a_radius)

  def _keep(self, shape, deterministic):
    p = self.cfg.hist_drop_prob
    if deterministic or p <= 0.0:
      return jnp.ones(shape, bool)
    return jax.random.bernoulli(self.make_rng("dropout"), 1.0 - p, shape)

  def _heads(self, x):
    return self.head(x), self.value_head(x)[..., 0]

  # -- teacher forcing ------------------------------------------------------------------------------
  def __call__(self, map_feats: MapFeatures, inp: AgentInputs, deterministic: bool = True) -> DecoderOutput:
    c = self.cfg
    A, T = inp.valid.shape
    W = c.time_window
    pos, head, valid = inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid
    prev_pos = jnp.concatenate([jnp.zeros_like(pos[:, :1]), pos[:, :-1]], 1)
    prev_valid = jnp.concatenate([jnp.zeros_like(valid[:, :1]), valid[:, :-1]], 1)
    motion = _motion(pos, head, prev_pos, prev_valid, valid, c.motion_feature)
    if c.motion_feature == "catk":
      motion = motion.at[:, 0].set(0.0)  # CAT-K: the first token has no previous pose, not the origin
    x = self._embed(inp.token_box, motion, inp.agent_type, inp.shape)
    emb = x

    # temporal: slot w is step t-1-w of the same agent
    tau = jnp.arange(1, W + 1)
    src_t = jnp.arange(T)[:, None] - tau[None]  # [T, W]
    src_c = jnp.clip(src_t, 0)
    keep = valid & self._keep((A, T), deterministic)
    t_mask = keep[:, :, None] & keep[:, src_c] & (src_t >= 0)[None]
    t_rel = rel_pose(pos[:, src_c], head[:, src_c], pos[:, :, None], head[:, :, None])
    t_rel = jnp.concatenate([t_rel, jnp.broadcast_to(-tau.astype(jnp.float32)[:, None], (A, T, W, 1))], -1)
    r_t = standardize(self.r_t_emb(t_rel))

    # map -> agent, per step (memory O(A M) per step, O(A T K) kept)
    m_idx, m_mask = jax.lax.map(lambda a: self._map_edges(map_feats, a[0], a[1]),
                                (pos.transpose(1, 0, 2), valid.T))
    m_idx, m_mask = m_idx.transpose(1, 0, 2), m_mask.transpose(1, 0, 2)
    m_rel = rel_pose(map_feats.pos[m_idx], map_feats.theta[m_idx], pos[:, :, None], head[:, :, None])
    r_m = standardize(self.r_map_emb(m_rel))
    m_pair = edge_pair(gather_standardized(map_feats.feat, m_idx), r_m)  # static sources: one gather for all layers

    # agent <-> agent, per step
    a_idx, a_mask = jax.vmap(self._a2a_edges, in_axes=(1, 1), out_axes=1)(pos, valid)  # [A, T, Ka]
    steps = jnp.arange(T)[None, :, None]
    a_rel = rel_pose(pos[a_idx, steps], head[a_idx, steps], pos[:, :, None], head[:, :, None])
    a_nbr = a_idx * T + steps
    r_a = standardize(self.r_a2a_emb(a_rel))

    t_nbr = jnp.arange(A)[:, None, None] * T + src_c[None]  # [A, T, W] rows of x.reshape(A * T, H)
    edges = BlockEdges(t_nbr=t_nbr, r_t=r_t, t_mask=t_mask, m_pair=m_pair, m_mask=m_mask, a_nbr=a_nbr,
                       r_a=r_a, a_mask=a_mask)
    x, (_, temps, maps, agents) = self.blocks(x, None, edges, deterministic)
    logits, value = self._heads(x)
    graph = AgentGraph(a2a_idx=a_idx, a2a_mask=a_mask, a2a_rel=a_rel, map_idx=m_idx, map_mask=m_mask)
    return DecoderOutput(logits=logits, value=value, temp=temps, map=maps, agent=agents, embedding=emb, graph=graph)

  # -- incremental ----------------------------------------------------------------------------------
  def step(self, map_feats: MapFeatures, cache: DecoderCache, new: AgentStepInputs,
           deterministic: bool = True) -> tuple[DecoderOutput, DecoderCache]:
    _, A, W, _ = cache.feats.shape
    pos, head, valid = new.pos.astype(jnp.float32), new.heading.astype(jnp.float32), new.valid
    x = self._embed(new.token_box, _motion(pos, head, cache.pos[:, 0], cache.valid[:, 0], valid, self.cfg.motion_feature),
                    cache.agent_type, cache.shape)
    emb = x

    tau = jnp.arange(1, W + 1)
    keep_new = valid & self._keep((A,), deterministic)
    keep_src = cache.valid & self._keep((A, W), deterministic)
    t_mask = keep_new[:, None] & keep_src
    t_rel = rel_pose(cache.pos, cache.heading, pos[:, None], head[:, None])
    t_rel = jnp.concatenate([t_rel, jnp.broadcast_to(-tau.astype(jnp.float32)[None, :, None], (A, W, 1))], -1)
    r_t = standardize(self.r_t_emb(t_rel))

    m_idx, m_mask = self._map_edges(map_feats, pos, valid)
    r_m = standardize(self.r_map_emb(rel_pose(map_feats.pos[m_idx], map_feats.theta[m_idx], pos[:, None],
                                              head[:, None])))
    m_pair = edge_pair(gather_standardized(map_feats.feat, m_idx), r_m)
    a_idx, a_mask = self._a2a_edges(pos, valid)
    a_rel = rel_pose(pos[a_idx], head[a_idx], pos[:, None], head[:, None])
    r_a = standardize(self.r_a2a_emb(a_rel))

    edges = BlockEdges(t_nbr=None, r_t=r_t, t_mask=t_mask, m_pair=m_pair, m_mask=m_mask, a_nbr=a_idx,
                       r_a=r_a, a_mask=a_mask)
    x, (inputs, temps, maps, agents) = self.blocks(x, cache.feats, edges, deterministic)
    logits, value = self._heads(x)
    push = lambda old, v: jnp.concatenate([v[:, None], old[:, :-1]], 1)
    new_cache = DecoderCache(
        feats=jnp.concatenate([inputs[:, :, None], cache.feats[:, :, :-1]], 2),
        pos=push(cache.pos, pos), heading=push(cache.heading, head), valid=push(cache.valid, valid),
        agent_type=cache.agent_type, shape=cache.shape)
    graph = AgentGraph(a2a_idx=a_idx, a2a_mask=a_mask, a2a_rel=a_rel, map_idx=m_idx, map_mask=m_mask)
    out = DecoderOutput(logits=logits, value=value, temp=temps, map=maps, agent=agents, embedding=emb, graph=graph)
    return out, new_cache


def init_cache(cfg: ModelConfig, agent_type, shape) -> DecoderCache:
  """An empty cache (no previous step valid) for agents of type [A] and shape [A, 3]."""
  A, W, H, L = agent_type.shape[0], cfg.time_window, cfg.hidden_dim, cfg.num_agent_layers
  return DecoderCache(feats=jnp.zeros((L, A, W, H), jnp.float32), pos=jnp.zeros((A, W, 2), jnp.float32),
                      heading=jnp.zeros((A, W), jnp.float32), valid=jnp.zeros((A, W), bool),
                      agent_type=agent_type.astype(jnp.int32), shape=shape.astype(jnp.float32))


def cache_from_output(cfg: ModelConfig, out: DecoderOutput, inp: AgentInputs) -> DecoderCache:
  """The cache after a teacher-forced call over T steps (e.g. the 2 history tokens): its last W steps."""
  W = cfg.time_window
  T = inp.valid.shape[1]
  layer_inputs = jnp.concatenate([out.embedding[None], out.agent[:-1]], 0)  # [L, A, T, H]
  src = T - 1 - jnp.arange(W)
  ok = src >= 0
  sc = jnp.clip(src, 0)
  return DecoderCache(
      feats=jnp.where(ok[None, None, :, None], layer_inputs[:, :, sc], 0.0),
      pos=jnp.where(ok[None, :, None], inp.pos[:, sc].astype(jnp.float32), 0.0),
      heading=jnp.where(ok[None], inp.heading[:, sc].astype(jnp.float32), 0.0),
      valid=inp.valid[:, sc] & ok[None],
      agent_type=inp.agent_type.astype(jnp.int32), shape=inp.shape.astype(jnp.float32))
