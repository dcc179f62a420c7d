"""One GAIL batch as pure functions: expert / policy sequences, discriminator scores and loss, rewards,
and the PPO + BC objective (paper Algorithm 1).

Shapes: S scenes, R rollouts per scene, A agents, T = 18 token steps, D = 16 decisions (tokens
2..17, the steps a rollout predicts), K neighbour slots, V vocabulary, H features. The expert
sequence is the tokenized log of the SIMULATED agents (real and valid at the current step, as
the rollout engine simulates), so expert and policy samples cover the same agents. A score at
step t sees the token taken at step t. Everything arrives and leaves as logits.

  data = jax.vmap(lambda s, r: prepare_scene(policy_params, model, table, s, r))(scenes, rollouts)
  expert, policy = disc_scores(disc, disc_params, data)      # Scores [S, A, D] / [S, R, A, D]
  r, r_social = rewards(policy, data.policy, disc_loss_cfg)        # [S, R, A, D]
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import optax

from decompgail_jax.models.agent_decoder import AgentInputs
from decompgail_jax.models.discriminator import (DiscOutput, continuous_inputs, interpolate_continuous, pair_graph,
                                                 with_continuous_inputs)
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.policy import SmartPolicy, agent_inputs
from decompgail_jax.rl import penalties, ppo
from decompgail_jax.rl import rewards as rw
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.sim import sampling
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.sim.rollout import NUM_HISTORY_TOKENS, RolloutOutput
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok
from decompgail_jax.tokens.map import MapTokens

H0 = NUM_HISTORY_TOKENS  # first scored token step (2)


@flax.struct.dataclass
class SceneData:
  """One scene's GAIL inputs (a leading S when vmapped).

  map_tokens: MapTokens; map_feats: MapFeatures of the policy's map encoder (stop_gradient).
  expert: AgentInputs [A, T], the tokenized log of the simulated agents.
  policy: AgentInputs [R, A, T], the rollouts (token indices, poses, validity the model was fed).
  bc_inputs: AgentInputs [A, T], the tokenized log of every real agent (BC, as in pretraining);
  bc_targets: i32 [A, T], bc_mask: bool [A, T] (recovery targets, smart_catk.md 7.1).
  actions: i32 [R, A, D] decisions; old_logp, old_value: f32 [R, A, D] from the rollout.
  valid_expert: bool [A, D]; valid_policy: bool [R, A, D] (scored agent steps; False in padding scenes).
  """
  map_tokens: MapTokens
  map_feats: MapFeatures
  expert: AgentInputs
  policy: AgentInputs
  bc_inputs: AgentInputs
  bc_targets: jnp.ndarray
  bc_mask: jnp.ndarray
  actions: jnp.ndarray
  old_logp: jnp.ndarray
  old_value: jnp.ndarray
  valid_expert: jnp.ndarray
  valid_policy: jnp.ndarray


@flax.struct.dataclass
class Scores:
  """Discriminator scores on the D scored steps, leading dims `...` ([S] expert, [S, R] policy).

  scene_logit f32 [..., A, D] (PS-GAIL: D's logit); inter_logit f32 [..., A, D, K] or None;
  pair_idx i32 / pair_mask bool / pair_dist f32 [..., A, D, K]: the neighbour set (pair_mask
  includes the ego's validity); valid bool [..., A, D].
  """
  scene_logit: jnp.ndarray
  inter_logit: jnp.ndarray | None
  pair_idx: jnp.ndarray
  pair_mask: jnp.ndarray
  pair_dist: jnp.ndarray
  valid: jnp.ndarray


def prepare_scene(policy_params, model: SmartPolicy, table: agent_tok.VocabTable, scene, ro: RolloutOutput,
                  ok=True, heading_threshold: float = 1.5, bc_noise: agent_tok.TokenNoise | None = None) -> SceneData:
  """One scene (no batch axis) and its rollouts (RolloutOutput fields without S) -> SceneData.

  bc_noise: the BC term's inputs and targets from SMART's noisy tokenization, as a policy
  pretrained with it was (else that term pulls it back to plain teacher forcing); the
  discriminator's expert samples stay the clean tokenized log."""
  tokens = agent_tok.tokenize_scene(scene, table, heading_threshold)
  bc_tokens = tokens if bc_noise is None else agent_tok.tokenize_scene(scene, table, heading_threshold, noise=bc_noise)
  mt = map_tok.map_tokens(scene, table.map_templates)
  mf = jax.lax.stop_gradient(model.apply({"params": policy_params}, mt, method=SmartPolicy.encode_map))
  sim = ro.agent_valid
  expert = agent_inputs(tokens, table, scene.agent_shape, valid=tokens.valid & sim[:, None])
  policy = jax.vmap(lambda i, p, h, v: agent_inputs(tokens, table, scene.agent_shape, pos=p, heading=h, valid=v,
                                                    idx=i))(ro.idx, ro.pos, ro.heading, ro.valid)
  bc_inputs = agent_inputs(bc_tokens, table, scene.agent_shape)
  target, mask = agent_tok.recovery_targets(table, bc_tokens.agent_type, bc_tokens.pos, bc_tokens.heading,
                                            bc_tokens.valid, bc_tokens.gt_pos_raw, bc_tokens.gt_head_raw,
                                            bc_tokens.gt_valid_raw)
  ok = jnp.asarray(ok, bool)
  return SceneData(map_tokens=mt, map_feats=mf, expert=expert, policy=policy, bc_inputs=bc_inputs,
                   bc_targets=target, bc_mask=mask & scene.agent_mask[:, None] & ok,
                   actions=ro.idx[..., H0:], old_logp=ro.log_prob, old_value=ro.value,
                   valid_expert=expert.valid[:, H0:] & ok, valid_policy=ro.valid[..., H0:] & ok)


# ------------------------------------------------------------------------------------------------
# Discriminator.

def _apply(disc, params, mf: MapFeatures, inp: AgentInputs, limit=None) -> DiscOutput:
  return disc.apply({"params": params}, mf, inp, limit)


def _stack(expert, policy):
  """expert [S, ...] and policy [S, R, ...] pytrees -> [S, R + 1, ...] (the expert at index 0)."""
  return jax.tree.map(lambda e, p: jnp.concatenate([e[:, None], p], 1), expert, policy)


def disc_outputs(disc, params, data: SceneData, limit=None) -> tuple[DiscOutput, DiscOutput]:
  """Full-sequence outputs: expert [S, A, T, ...], policy [S, R, A, T, ...] (limit: the runtime
  neighbour cap of `discriminator.pair_graph`).

  Both go through ONE vmapped call (the expert sequence stacked in front of the rollouts), so the
  discriminator is traced, differentiated and compiled once."""
  inp = _stack(data.expert, data.policy)
  out = jax.vmap(lambda mf, seqs: jax.vmap(lambda i: _apply(disc, params, mf, i, limit))(seqs))(data.map_feats, inp)
  return jax.tree.map(lambda a: a[:, 0], out), jax.tree.map(lambda a: a[:, 1:], out)


def scored(out: DiscOutput, valid) -> Scores:
  """The D scored steps (tokens 2..17) of full-sequence outputs; valid bool [..., A, D]."""
  pairs = lambda a: a[..., H0:, :]  # [..., A, T, K] -> [..., A, D, K]
  inter = None if out.inter_logit is None else pairs(out.inter_logit)
  return Scores(scene_logit=out.scene_logit[..., H0:], inter_logit=inter, pair_idx=pairs(out.pairs.idx),
                pair_mask=pairs(out.pairs.mask) & valid[..., None], pair_dist=pairs(out.pairs.rel[..., 0]),
                valid=valid)


def disc_scores(disc, params, data: SceneData, limit=None) -> tuple[Scores, Scores]:
  """Scores of the expert [S, A, D] and policy [S, R, A, D] sequences."""
  e, p = disc_outputs(disc, params, data, limit=limit)
  return scored(e, data.valid_expert), scored(p, data.valid_policy)


def interaction_weights(s: Scores, cfg: DiscLossConfig):
  """w_ij [..., A, D, K] (decay alpha exp(-d/beta) or mean), 0 on padded pairs."""
  return rw.pair_weights(s.pair_dist, s.pair_mask, cfg.interaction_weighting, cfg.w_alpha, cfg.w_beta)


def _terms(s: Scores, cfg: DiscLossConfig):
  """(scene logits or None, interaction logits or None, weights or None) under the ablation switches."""
  decomposed = s.inter_logit is not None
  scene = s.scene_logit if (cfg.scene_realism or not decomposed) else None
  if decomposed and cfg.interaction_realism:
    return scene, s.inter_logit, interaction_weights(s, cfg)
  return scene, None, None


def step_logit(out: DiscOutput, valid, cfg: DiscLossConfig):
  """Per agent step, all T steps: the weighted sum of the enabled logit terms, 0 where not scored.

  (what gradient penalties differentiate: f32 [..., A, T]; valid bool [..., A, D]). The weights
  w_ij are the loss's fixed weighting of the terms, not part of D: constants to the penalty."""
  s = scored(out, valid)
  scene, inter, w = _terms(s, cfg)
  w = None if w is None else jax.lax.stop_gradient(w)
  z = jnp.zeros(s.valid.shape, jnp.float32)
  if scene is not None:
    z = z + scene
  if inter is not None:
    z = z + jnp.sum(w * inter, -1)
  z = jnp.where(s.valid, z, 0.0)
  pad = [(0, 0)] * (z.ndim - 1) + [(H0, 0)]
  return jnp.pad(z, pad)


def _penalty_sequences(data: SceneData, kind: str):
  """What a penalty differentiates at: (seqs AgentInputs [S, R', A, T], scored valid bool [S, R', A, D],
  x_real, x_fake f32 [S, R', A, T, 11] continuous inputs); R' = 1 for R1 (the expert), else R.

  WGAN-GP's sequences are the rollouts with the agent steps valid in both them and the expert
  (an interpolate needs both ends)."""
  R = data.valid_policy.shape[1]
  expert = jax.tree.map(lambda a: jnp.repeat(a[:, None], 1 if kind == "r1" else R, 1), data.expert)
  x_real = continuous_inputs(expert)
  if kind == "r1":
    return expert, data.valid_expert[:, None], x_real, x_real
  x_fake = continuous_inputs(data.policy)
  if kind == "r2":
    return data.policy, data.valid_policy, x_real, x_fake
  both = data.policy.replace(valid=data.policy.valid & expert.valid)
  return both, data.valid_policy & data.valid_expert[:, None], x_real, x_fake


def gradient_penalty(disc, params, data: SceneData, cfg: DiscLossConfig, key, limit=None) -> jnp.ndarray:
  """cfg.gradient_penalty w.r.t. the discriminator's continuous inputs (`continuous_inputs`: each
  agent step's pose and token box; the graph, motion and edge features are recomputed from them).

  One row per agent step; the mean runs over the scored ones (valid_expert / valid_policy:
  simulated agent, valid at the step, real scene): history steps are context, not samples, and
  padding neither counts nor dilutes. R1 differentiates at the expert sequences, R2 at the
  rollouts, WGAN-GP at x_p + e (x_e - x_p) between a rollout and its scene's expert sequence with
  one e ~ U[0, 1) per (scene, rollout): a whole sequence moves together, so displacements and
  relative poses stay between the two samples' (a per-row e would make motions neither has).
  """
  kind = cfg.gradient_penalty
  if kind == "none":
    return jnp.zeros((), jnp.float32)
  seqs, valid, x_real, x_fake = _penalty_sequences(data, kind)
  shape = x_real.shape  # [S, R', A, T, F]

  def d_fn(rows):  # [S R' A T, F] -> step logits [S R' A T]
    inp = with_continuous_inputs(seqs, rows.reshape(shape))
    out = jax.vmap(lambda mf, ss: jax.vmap(lambda i: _apply(disc, params, mf, i, limit))(ss))(
        data.map_feats, inp)
    return step_logit(out, valid, cfg).reshape(-1)

  def mix(xr, xf, k):  # one e per (scene, rollout) sequence
    eps = jax.random.uniform(k, shape[:2] + (1, 1, 1))
    return interpolate_continuous(xr.reshape(shape), xf.reshape(shape), eps).reshape(xr.shape)

  rows_valid = jnp.pad(valid, [(0, 0)] * 3 + [(H0, 0)]).reshape(-1)  # history steps: not rows
  flat = lambda x: x.reshape(-1, shape[-1])
  return penalties.gradient_penalty(kind, d_fn, flat(x_real), flat(x_fake), key, rows_valid, mix)


def disc_loss(params, disc, data: SceneData, cfg: DiscLossConfig, key, limit=None) -> tuple[jnp.ndarray, dict]:
  """BCE (expert 1, policy 0; interaction terms weighted by w_ij) + gp_weight x gradient penalty.

  limit: the discriminator's runtime neighbour cap (`discriminator.pair_graph`), or None.
  Returns (loss, aux) with aux["expert"], aux["policy"]: the Scores (before this update)."""
  e_out, p_out = disc_outputs(disc, params, data, limit=limit)
  e, p = scored(e_out, data.valid_expert), scored(p_out, data.valid_policy)
  es, ei, we = _terms(e, cfg)
  ps, pi, wp = _terms(p, cfg)
  bce, parts = rw.discriminator_bce(es, ps, ei, pi, we, wp, e.valid, p.valid)
  gp = gradient_penalty(disc, params, data, cfg, key, limit)
  loss = bce + cfg.gp_weight * gp
  aux = {"expert": jax.lax.stop_gradient(e), "policy": jax.lax.stop_gradient(p), "bce": bce, "gp": gp}
  aux.update(parts)
  return loss, aux


# ------------------------------------------------------------------------------------------------
# Rewards.

def social_graph(policy_inputs: AgentInputs, valid, cfg: DiscLossConfig):
  """The social reward's neighbour set over rollouts `policy_inputs` [S, R, A, T] (valid [S, R, A, D]):
  (idx i32, mask bool, dist f32) [S, R, A, D, K]."""
  g = jax.vmap(jax.vmap(lambda inp: pair_graph(inp.pos.astype(jnp.float32), inp.heading.astype(jnp.float32),
                                               inp.valid, cfg.social_k, cfg.social_radius)))(policy_inputs)
  mask = g.mask[..., H0:, :] & valid[..., None]
  return g.idx[..., H0:, :], mask, g.rel[..., H0:, :, 0]


def rewards(policy: Scores, policy_inputs: AgentInputs, cfg: DiscLossConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
  """(agent reward r, social reward r_S) f32 [S, R, A, D], 0 where not valid.

  policy: the rollouts' Scores [S, R, A, D]; policy_inputs: their sequences (`SceneData.policy`).
  Decomposed: r = -log(1 - S) - sum_j w_ij log(1 - I) under the switches; PS-GAIL: r = -log(1 - D).
  r_S = r + sum_j lambda_ij r_j over the social neighbour set (lambda: decay / mean / none)."""
  scene, inter, w = _terms(policy, cfg)
  r = rw.agent_reward(scene, inter, w, policy.valid)
  idx, mask, dist = social_graph(policy_inputs, policy.valid, cfg)
  lam = rw.pair_weights(dist, mask, cfg.social_weighting, cfg.lambda_alpha, cfg.lambda_beta)
  return r, jnp.where(policy.valid, rw.social_reward(r, lam, idx), 0.0)


# ------------------------------------------------------------------------------------------------
# Policy.

def _entropy(logits):
  logp = jax.nn.log_softmax(logits.astype(jnp.float32), -1)
  return -jnp.sum(jnp.exp(logp) * logp, -1)


def policy_loss(params, model: SmartPolicy, data: SceneData, adv, returns, cfg: PolicyLossConfig,
                rcfg: RolloutConfig) -> tuple[jnp.ndarray, dict]:
  """PPO clipped surrogate + value_weight x value loss + bc_weight x BC cross-entropy - entropy bonus.

  adv, returns f32 [S, R, A, D]. The new log-probs come from a teacher-forced forward over each
  rollout's token sequence (position t predicts token t+1, so decisions are positions 1..16),
  under the rollout's distribution (`rcfg`). With a frozen map encoder its features are the
  precomputed ones; `cfg.unfreeze_map` re-encodes the map with gradients."""
  v = {"params": params}

  def scene(d: SceneData):
    mf = model.apply(v, d.map_tokens, method=SmartPolicy.encode_map) if cfg.unfreeze_map else d.map_feats
    # The BC sequence rides along the rollouts as index 0: one traced forward for both.
    seqs = jax.tree.map(lambda b, p: jnp.concatenate([b[None], p], 0), d.bc_inputs, d.policy)
    out = jax.vmap(lambda inp: model.apply(v, mf, inp, method=SmartPolicy.forward))(seqs)
    logits = out.logits[1:, :, H0 - 1:-1]  # [R, A, D, V]: position t predicts token t + 1
    return (sampling.log_prob(logits, d.actions, rcfg), out.value[1:, :, H0 - 1:-1], _entropy(logits),
            out.logits[0])

  logp, value, ent, bc_logits = jax.vmap(scene)(data)
  valid = data.valid_policy
  pg, aux = ppo.clipped_surrogate(logp, data.old_logp, adv, valid, cfg.clip)
  vl = ppo.value_loss(value, returns, valid)
  entropy = ppo.masked_mean(ent, valid)
  n = jnp.maximum(data.bc_mask.sum(), 1.0)
  labels = optax.smooth_labels(jax.nn.one_hot(data.bc_targets, bc_logits.shape[-1]), cfg.label_smoothing)
  bc = jnp.sum(optax.softmax_cross_entropy(bc_logits.astype(jnp.float32), labels) * data.bc_mask) / n
  loss = pg + cfg.value_weight * vl + cfg.bc_weight * bc - cfg.entropy_weight * entropy
  aux.update(policy_loss=pg, value_loss=vl, entropy=entropy, bc_loss=bc)
  return loss, aux
