"""GAIL discriminators over teacher-forced token sequences (paper section 4.2): decomposed and PS-GAIL.

Both score every (agent, token step) of an `AgentInputs` sequence [A, T] (the expert's tokenized
log or a rollout); the input at step t is the token taken at step t (its final box) and the
motion it produced, so the score judges the action. They share the policy's map features
(`MapFeatures`, computed by the caller with the policy's frozen map encoder) and own every other
weight. Scores are LOGITS: S = sigmoid(scene_logit), I = sigmoid(inter_logit), D = sigmoid(logit).

- `DecomposedDiscriminator`: own node embedding (the policy's agent-node recipe) -> L_t
  TEMPORAL-ONLY attention layers -> `temp` [A, T, H] -> L_m map->agent layers -> `map` [A, T, H].
  Scene realism S_t^i = sigmoid(MLP(map_t^i)); interaction realism
  I_t^ij = sigmoid(MLP([temp_t^i, RPE_t^ij, temp_t^j])) for the K nearest valid agents j within
  `a2a_radius` (fixed-size set, masked). By construction S^i depends on agent i and the map only,
  I^ij on agents i and j only (tested bit for bit).
- `PSGailDiscriminator`: own embedding -> L blocks of temporal -> map->agent -> agent<->agent
  attention (the policy decoder's layout) over the K nearest agents (K = 0: every agent within the
  radius) -> D = sigmoid(MLP(agent_t^i)).
- disc.backbone = "policy" (PS-GAIL only): the policy's agent decoder with a binary head in place of
  its action head, initialised from the BC checkpoint (`policy_discriminator.PolicyDiscriminator`;
  `make_discriminator(cfg, model_cfg)`).

  disc = make_discriminator(DiscConfig(kind="decomposed", ...))
  params = init_params(disc, seed, map_feats, inputs)            # numpy init, no jit needed
  out = disc.apply({"params": params}, map_feats, inputs)        # DiscOutput, per scene (vmap)
  x = disc.apply(v, inputs, method="embed"); out = disc.apply(v, map_feats, inputs, x, method="score")

Gradient penalties differentiate the whole discriminator w.r.t. its continuous inputs
(`continuous_inputs`: each agent step's pose and token box), rebuilt with `with_continuous_inputs`.
"""
from __future__ import annotations

import dataclasses

import flax
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from decompgail_jax.configlib import dataclass_from
from decompgail_jax.models.agent_decoder import AgentInputs
from decompgail_jax.models.graph import nearest, rel_pose
from decompgail_jax.models.layers import (FourierEmbedding, GraphAttention, MLPEmbedding, MLPLayer, emb_init,
                                          gather_standardized, numpy_init, rel_pose_table, standardize)
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.tokens.agent import wrap_angle

KINDS = ("decomposed", "ps_gail")
BACKBONES = ("separate", "policy")


@dataclasses.dataclass(frozen=True)
class DiscConfig:
  """Discriminator hyperparameters (hashable: a Linen attribute and a jit static).

  kind: "decomposed" or "ps_gail".
  backbone: "separate" (the networks below) or "policy" (PS-GAIL only: the policy's agent decoder
  with a binary head, `policy_discriminator.PolicyDiscriminator`; it takes its sizes from the
  policy's ModelConfig and reads only mlp_width, a2a_radius, k_neighbours of these fields).
  hidden_dim / num_heads / head_dim / num_freq_bands / mlp_embed_width: as the policy's ModelConfig.
  mlp_width: width of the 2-layer score MLPs (paper Table 3: 128).
  num_temporal_layers, num_map_layers: L_t and L_m of the decomposed discriminator.
  num_blocks: temporal -> map -> agent blocks of the PS-GAIL discriminator.
  time_window: temporal attention reach (tokens); pl2a_radius / k_map_agent: map->agent edges.
  a2a_radius / k_neighbours: the neighbour set (interaction pairs, or PS-GAIL's agent-agent
  edges): the k nearest valid agents within the radius; k_neighbours <= 0 means all of them.
  runtime_k: the fine-tune's compiled stage builds the all-agents set and caps it at k_neighbours
  at run time (`pair_graph`'s limit), so fine-tunes that differ only in k_neighbours share one
  compiled discriminator stage (the demo's PS-GAIL variants) for the all-agents set's compute.
  The module itself ignores it (a caller passes the limit).
  rel_table_points / temporal_max_dist: as the policy's ModelConfig: the relative-pose (edge)
  embeddings read from 1024-point tables by cubic Hermite interpolation, 0 evaluates them per
  edge. They are most of the discriminator update's flops; same parameters either way.
  """
  kind: str = "decomposed"
  backbone: str = "separate"
  hidden_dim: int = 128
  num_heads: int = 8
  head_dim: int = 16
  num_freq_bands: int = 64
  mlp_embed_width: int = 128
  mlp_width: int = 128
  num_temporal_layers: int = 2
  num_map_layers: int = 2
  num_blocks: int = 2
  time_window: int = 6
  pl2a_radius: float = 30.0
  k_map_agent: int = 64
  a2a_radius: float = 60.0
  k_neighbours: int = 0
  runtime_k: bool = False
  num_agent_types: int = 3
  rel_table_points: int = 1024
  temporal_max_dist: float = 150.0

  def __post_init__(self):
    if self.kind not in KINDS:
      raise ValueError(f"disc.kind={self.kind!r} is not one of {KINDS}")
    if self.backbone not in BACKBONES:
      raise ValueError(f"disc.backbone={self.backbone!r} is not one of {BACKBONES}")
    if self.backbone == "policy" and self.kind != "ps_gail":
      raise ValueError(f"disc.backbone='policy' needs disc.kind='ps_gail', not {self.kind!r}")

  def rel_table(self, max_dist: float, steps: int = 0) -> tuple:
    """`layers.rel_pose_table` at `rel_table_points`."""
    return rel_pose_table(self.rel_table_points, max_dist, steps)

  @classmethod
  def from_config(cls, cfg) -> "DiscConfig":
    """From a ConfigDict / dict with (a subset of) these fields; unknown fields are an error."""
    return dataclass_from(cls, cfg, name="disc")


@flax.struct.dataclass
class PairGraph:
  """Fixed-size neighbour sets per (agent, step): idx i32 [A, T, K] (agent index), mask bool [A, T, K],
  rel f32 [A, T, K, 3] ([distance, signed angle, heading difference] of the neighbour in the agent's frame)."""
  idx: jnp.ndarray
  mask: jnp.ndarray
  rel: jnp.ndarray


@flax.struct.dataclass
class DiscOutput:
  """Scores of one sequence, all T steps (callers keep the predicted ones).

  scene_logit f32 [A, T]: decomposed S logit, or PS-GAIL's D logit.
  inter_logit f32 [A, T, K] or None (PS-GAIL): I logit per neighbour slot of `pairs`.
  pairs: PairGraph (the interaction set, or PS-GAIL's agent-agent edges).
  embedding f32 [A, T, H]: the learned node embeddings (`embed`'s output).
  """
  scene_logit: jnp.ndarray
  inter_logit: jnp.ndarray | None
  pairs: PairGraph
  embedding: jnp.ndarray


# ------------------------------------------------------------------------------------------------
# Continuous inputs (what gradient penalties differentiate).

CONTINUOUS_DIM = 11  # [x, y, heading, token_box (8)]
HEADING_COL = 2


def continuous_inputs(inp: AgentInputs) -> jnp.ndarray:
  """f32 [..., A, T, 11]: per agent step [pos (2), heading, token_box (8)].

  These are the discriminator's continuous inputs: the per-node values a rollout changes (expert
  and policy sequences differ only in them and in validity); every feature the discriminator
  computes (motion, temporal / map / pair relative poses, node embedding) is a function of them.
  agent_type, shape and valid are discrete or fixed per agent and stay closed over."""
  f = lambda a: a.astype(jnp.float32)
  return jnp.concatenate([f(inp.pos), f(inp.heading)[..., None], f(inp.token_box)], -1)


def with_continuous_inputs(inp: AgentInputs, x) -> AgentInputs:
  """`inp` with its pose and token box replaced by x [..., A, T, 11] (`continuous_inputs` layout)."""
  return inp.replace(pos=x[..., :HEADING_COL], heading=x[..., HEADING_COL], token_box=x[..., HEADING_COL + 1:])


def interpolate_continuous(x_real, x_fake, eps) -> jnp.ndarray:
  """x_fake + eps (x_real - x_fake) for x [..., 11] (eps broadcastable to x[..., :1]); the heading
  goes along the shorter arc, so interpolating across the +-pi seam stays between the two."""
  delta = x_real - x_fake
  delta = delta.at[..., HEADING_COL].set(wrap_angle(delta[..., HEADING_COL]))
  return x_fake + eps * delta


# Below this offset (m) the direction of p_s - p_d is noise (log jitter, a "stay" token): the
# angle's derivative is capped at 1 / _MIN_OFFSET per metre instead of growing as 1 / |p_s - p_d|.
_MIN_OFFSET = 1e-2


@jax.custom_jvp
def _rel_pose(src_pos, src_head, dst_pos, dst_head):
  """`graph.rel_pose`, same values, with derivatives finite at coincident points (0 there; the
  plain sqrt / arctan2 give NaN, e.g. a stationary agent's motion or a padded slot)."""
  return rel_pose(src_pos, src_head, dst_pos, dst_head)


@_rel_pose.defjvp
def _rel_pose_jvp(primals, tangents):
  sp, sh, dp, dh = primals
  tsp, tsh, tdp, tdh = tangents
  out = rel_pose(sp, sh, dp, dh)
  d, td = sp - dp, tsp - tdp
  r2 = d[..., 0] ** 2 + d[..., 1] ** 2
  some = r2 > 0
  # d|d| = d.td / |d|; angle = atan2(d_y, d_x) - theta_d, so d angle = (d x td) / |d|^2 - d theta_d.
  t_dist = jnp.where(some, jnp.sum(d * td, -1) / jnp.sqrt(jnp.where(some, r2, 1.0)), 0.0)
  t_ang = jnp.where(some, (d[..., 0] * td[..., 1] - d[..., 1] * td[..., 0]) / jnp.maximum(r2, _MIN_OFFSET ** 2)
                    - tdh, 0.0)
  t = [jnp.broadcast_to(a, out.shape[:-1]) for a in (t_dist, t_ang, tsh - tdh)]
  return out, jnp.stack(t, -1).astype(out.dtype)


def pair_graph(pos, heading, valid, k: int, radius: float, limit=None) -> PairGraph:
  """The k nearest other valid agents within `radius` at every step (k <= 0: all of them).

  pos f32 [A, T, 2], heading f32 [A, T], valid bool [A, T]. Ties go to the lower index.
  limit: None, or an i32 scalar (may be traced): only the `limit` nearest of the k slots are
  unmasked, so one compiled program serves every neighbour count up to k (slots nearest first).
  """
  A, T = valid.shape
  k = A if k <= 0 else k

  def one(p, v):
    allowed = v[None, :] & v[:, None] & ~jnp.eye(A, dtype=bool)
    return nearest(p, p, allowed, k, radius)

  idx, mask = jax.vmap(one, in_axes=(1, 1), out_axes=1)(pos, valid)
  if limit is not None:
    mask = mask & (jnp.arange(idx.shape[-1]) < limit)
  steps = jnp.arange(T)[None, :, None]
  rel = _rel_pose(pos[idx, steps], heading[idx, steps], pos[:, :, None], heading[:, :, None])
  return PairGraph(idx=idx, mask=mask, rel=rel)


def _motion(pos, heading, valid):
  """[A, T, 2]: |m| and the angle of m = pos_t - pos_{t-1} in the current frame; 0 without both ends."""
  prev_pos = jnp.concatenate([jnp.zeros_like(pos[:, :1]), pos[:, :-1]], 1)
  prev_valid = jnp.concatenate([jnp.zeros_like(valid[:, :1]), valid[:, :-1]], 1)
  f = _rel_pose(pos, heading, prev_pos, heading)[..., :2]
  return jnp.where((prev_valid & valid)[..., None], f, 0.0)


def _temporal_edges(pos, heading, valid, window: int):
  """Per-agent causal window: (src flat index [A, T, W] into A*T nodes, rel [A, T, W, 4], mask [A, T, W])."""
  A, T = valid.shape
  tau = jnp.arange(1, window + 1)
  src = jnp.arange(T)[:, None] - tau[None]
  src_c = jnp.clip(src, 0)
  mask = valid[:, :, None] & valid[:, src_c] & (src >= 0)[None]
  rel = _rel_pose(pos[:, src_c], heading[:, src_c], pos[:, :, None], heading[:, :, None])
  rel = jnp.concatenate([rel, jnp.broadcast_to(-tau.astype(jnp.float32)[:, None], (A, T, window, 1))], -1)
  return jnp.arange(A)[:, None, None] * T + src_c[None], rel, mask


def _map_edges(map_feats: MapFeatures, pos, heading, valid, k: int, radius: float):
  """Per step: the k nearest valid map tokens of each agent: (idx [A, T, K], rel [A, T, K, 3], mask)."""
  mpos, mtheta, mmask = (jnp.asarray(a) for a in (map_feats.pos, map_feats.theta, map_feats.mask))

  def one(a):
    p, v = a
    return nearest(p, mpos, mmask[None, :] & v[:, None], k, radius)

  idx, mask = jax.lax.map(one, (pos.transpose(1, 0, 2), valid.T))
  idx, mask = idx.transpose(1, 0, 2), mask.transpose(1, 0, 2)
  rel = _rel_pose(mpos[idx], mtheta[idx], pos[:, :, None], heading[:, :, None])
  return idx, rel, mask


class NodeEmbedding(nn.Module):
  """The policy's agent-node input recipe with its own weights: fusion MLP of [per-type token-box
  embedding ; Fourier(motion) + type embedding + shape MLP] -> [A, T, H]."""
  cfg: DiscConfig

  @nn.compact
  def __call__(self, inp: AgentInputs):
    c = self.cfg
    H = c.hidden_dim
    t = inp.agent_type[:, None, None]
    embs = [MLPEmbedding(H, c.mlp_embed_width, name=f"token_emb_{n}") for n in ("veh", "ped", "cyc")]
    tok = sum(jnp.where(t == k, e(inp.token_box), 0.0) for k, e in enumerate(embs))
    motion = _motion(inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid)
    type_e = nn.Embed(c.num_agent_types, H, embedding_init=emb_init, name="type_emb")(inp.agent_type)[:, None]
    shape_e = MLPLayer(H, H, name="shape_emb")(inp.shape.astype(jnp.float32))[:, None]
    cats = [jnp.broadcast_to(e, motion.shape[:-1] + (H,)) for e in (type_e, shape_e)]
    xa = FourierEmbedding(H, 2, c.num_freq_bands, name="motion_emb")(motion, cats)
    return MLPEmbedding(H, c.mlp_embed_width, name="fusion")(jnp.concatenate([tok, xa], -1))


def _attn(c: DiscConfig, bipartite: bool, name: str) -> GraphAttention:
  return GraphAttention(c.hidden_dim, c.num_heads, c.head_dim, 0.0, bipartite=bipartite, name=name)


class DecomposedDiscriminator(nn.Module):
  """Scene realism from temporal + map->agent features, interaction realism from pairs of temporal
  features (no agent-agent attention anywhere)."""
  cfg: DiscConfig

  def setup(self):
    c = self.cfg
    H, F = c.hidden_dim, c.num_freq_bands
    self.node = NodeEmbedding(c, name="node_emb")
    self.r_t_emb = FourierEmbedding(H, 4, F, c.rel_table(c.temporal_max_dist, c.time_window), name="r_temporal")
    self.r_m_emb = FourierEmbedding(H, 3, F, c.rel_table(c.pl2a_radius), name="r_map_agent")
    self.r_pair_emb = FourierEmbedding(H, 3, F, c.rel_table(c.a2a_radius), name="r_pair")
    self.t_attn = [_attn(c, False, f"temporal_attn_{l}") for l in range(c.num_temporal_layers)]
    self.m_attn = [_attn(c, True, f"map_agent_attn_{l}") for l in range(c.num_map_layers)]
    self.scene_head = MLPLayer(c.mlp_width, 1, name="scene_head")
    self.inter_head = MLPLayer(c.mlp_width, 1, name="inter_head")

  def embed(self, inp: AgentInputs):
    """Node inputs [A, T, H]."""
    return self.node(inp)

  def score(self, map_feats: MapFeatures, inp: AgentInputs, x, limit=None) -> DiscOutput:
    """Scores given node inputs x [A, T, H] (from `embed`);
    limit: a runtime cap on the neighbour count (`pair_graph`)."""
    c = self.cfg
    A, T = inp.valid.shape
    H = c.hidden_dim
    pos, head, valid = inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid
    emb = x
    t_nbr, t_rel, t_mask = _temporal_edges(pos, head, valid, c.time_window)
    r_t = standardize(self.r_t_emb(t_rel))
    for layer in self.t_attn:
      x = layer(x, gather_standardized(x.reshape(A * T, H), t_nbr), r_t, t_mask, True)
    temp = x
    m_idx, m_rel, m_mask = _map_edges(map_feats, pos, head, valid, c.k_map_agent, c.pl2a_radius)
    r_m = standardize(self.r_m_emb(m_rel))
    m_src = gather_standardized(map_feats.feat, m_idx)
    for layer in self.m_attn:
      x = layer(x, m_src, r_m, m_mask, True)
    scene = self.scene_head(x)[..., 0]
    pairs = pair_graph(pos, head, valid, c.k_neighbours, c.a2a_radius, limit)
    steps = jnp.arange(T)[None, :, None]
    temp_j = temp[pairs.idx, steps]  # [A, T, K, H]
    temp_i = jnp.broadcast_to(temp[:, :, None], temp_j.shape)
    inter = self.inter_head(jnp.concatenate([temp_i, self.r_pair_emb(pairs.rel), temp_j], -1))[..., 0]
    return DiscOutput(scene_logit=scene, inter_logit=inter, pairs=pairs, embedding=emb)

  def __call__(self, map_feats: MapFeatures, inp: AgentInputs, limit=None) -> DiscOutput:
    return self.score(map_feats, inp, self.embed(inp), limit)


class PSGailDiscriminator(nn.Module):
  """The monolithic local discriminator: D = sigmoid(MLP(agent_t^i)) after full attention blocks."""
  cfg: DiscConfig

  def setup(self):
    c = self.cfg
    H, F = c.hidden_dim, c.num_freq_bands
    self.node = NodeEmbedding(c, name="node_emb")
    self.r_t_emb = FourierEmbedding(H, 4, F, c.rel_table(c.temporal_max_dist, c.time_window), name="r_temporal")
    self.r_m_emb = FourierEmbedding(H, 3, F, c.rel_table(c.pl2a_radius), name="r_map_agent")
    self.r_a_emb = FourierEmbedding(H, 3, F, c.rel_table(c.a2a_radius), name="r_agent_agent")
    self.t_attn = [_attn(c, False, f"temporal_attn_{l}") for l in range(c.num_blocks)]
    self.m_attn = [_attn(c, True, f"map_agent_attn_{l}") for l in range(c.num_blocks)]
    self.a_attn = [_attn(c, False, f"agent_agent_attn_{l}") for l in range(c.num_blocks)]
    self.head = MLPLayer(c.mlp_width, 1, name="score_head")

  def embed(self, inp: AgentInputs):
    return self.node(inp)

  def score(self, map_feats: MapFeatures, inp: AgentInputs, x, limit=None) -> DiscOutput:
    c = self.cfg
    A, T = inp.valid.shape
    H = c.hidden_dim
    pos, head, valid = inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32), inp.valid
    emb = x
    t_nbr, t_rel, t_mask = _temporal_edges(pos, head, valid, c.time_window)
    r_t = standardize(self.r_t_emb(t_rel))
    m_idx, m_rel, m_mask = _map_edges(map_feats, pos, head, valid, c.k_map_agent, c.pl2a_radius)
    r_m = standardize(self.r_m_emb(m_rel))
    m_src = gather_standardized(map_feats.feat, m_idx)
    pairs = pair_graph(pos, head, valid, c.k_neighbours, c.a2a_radius, limit)
    a_nbr = pairs.idx * T + jnp.arange(T)[None, :, None]
    r_a = standardize(self.r_a_emb(pairs.rel))
    for l in range(c.num_blocks):
      x = self.t_attn[l](x, gather_standardized(x.reshape(A * T, H), t_nbr), r_t, t_mask, True)
      x = self.m_attn[l](x, m_src, r_m, m_mask, True)
      x = self.a_attn[l](x, gather_standardized(x.reshape(A * T, H), a_nbr), r_a, pairs.mask, True)
    return DiscOutput(scene_logit=self.head(x)[..., 0], inter_logit=None, pairs=pairs, embedding=emb)

  def __call__(self, map_feats: MapFeatures, inp: AgentInputs, limit=None) -> DiscOutput:
    return self.score(map_feats, inp, self.embed(inp), limit)


def make_discriminator(cfg: DiscConfig, model=None) -> nn.Module:
  """The discriminator of `cfg`; model: the policy's ModelConfig (needed by backbone "policy")."""
  if cfg.backbone == "policy":
    from decompgail_jax.models.policy_discriminator import PolicyDiscriminator  # it imports this module
    if model is None:
      raise ValueError("disc.backbone='policy' needs the policy's ModelConfig (make_discriminator(cfg, model))")
    return PolicyDiscriminator(cfg, model)
  return DecomposedDiscriminator(cfg) if cfg.kind == "decomposed" else PSGailDiscriminator(cfg)


def param_shapes(disc: nn.Module, map_feats: MapFeatures, inp: AgentInputs) -> dict:
  """The parameter tree's shapes (`jax.eval_shape` of `init`, nothing computed)."""
  return jax.eval_shape(lambda k, m, a: disc.init(k, m, a)["params"], jax.random.key(0), map_feats, inp)


def init_params(disc: nn.Module, seed: int, map_feats: MapFeatures, inp: AgentInputs) -> dict:
  """Parameters with `init`'s structure and the reference distributions, drawn with numpy from
  `seed` (deterministic; ready in about a second, where a jitted `init` compiles for tens)."""
  return numpy_init(param_shapes(disc, map_feats, inp), seed)
