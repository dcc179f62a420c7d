"""DecompGAIL / PS-GAIL fine-tuning: the train state, the iteration (three jitted stages) and the loop.

One iteration (paper Algorithm 1, Table 3: fresh rollouts every step, one update each):
  1. rollouts of the current policy (the rollout engine, full softmax at temperature 1),
  2. one discriminator update (its own AdamW, lr 1e-4) on expert vs policy sequences,
  3. rewards from the discriminator's scores (before its update, as Algorithm 1 orders it),
     social rewards, GAE over the 16 decisions,
  4. one PPO + value + BC update of the policy (AdamW lr 5e-5, wd 0.01; the map encoder frozen
     by optax masking unless `gail.unfreeze_map`).
Stages 1 / 2-3 / 4 are jitted separately over a ('data',) mesh (`make_iteration_fn`): scene
batch sharded, state replicated, params and optimizer states donated.

`train_and_evaluate(config, workdir, init)` restores a BC checkpoint (`init`, a bin/train_bc
workdir) to start, or resumes from the newest checkpoint in `workdir` exactly: the state holds
both params, both optimizer states, the step and the loop key; iteration n uses
fold_in(key, n) and the n-th training batch.

JSONL keys (every `log_every` iterations): disc/{expert,policy}_{scene,inter}_{mean,std} (scores
in [0, 1]; PS-GAIL has no inter keys and its "scene" is D), disc/policy_score_{mean,std} (S, or
D), disc/loss, disc/bce, disc/gp, reward/mean, reward/std (the social reward PPO optimises),
reward/agent_mean, ppo/{clip_fraction,approx_kl,entropy,value_loss,policy_loss}, bc/loss,
steps_per_sec; every `eval_every`: eval/<WOSAC field> and eval/<bucket> on a fixed validation subset.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
import signal
import sys
import time
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from decompgail_jax.data import scene as scene_lib
from decompgail_jax.errors import UserError
from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.policy import SmartPolicy, agent_inputs, param_shapes
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.rl import gae as gae_lib
from decompgail_jax.rl import gail_batch as gb
from decompgail_jax.rl import ppo
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.sim import rollout as rollout_lib
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok
from decompgail_jax.train import checkpointing, mesh as mesh_lib, metrics_log, optim
from decompgail_jax.train import resume_guard, workdir_lock
from decompgail_jax.train.bc import StopSignals, TrainingDivergedError
from decompgail_jax.xla_options import compiler_options, rollout_compiler_options

_log = logging.getLogger(__name__)


@flax.struct.dataclass
class GailState:
  """Everything a GAIL run needs to continue exactly (replicated over the mesh).

  step: i32 [] iterations done; policy_params / disc_params: pytrees; policy_opt_state /
  disc_opt_state: their optimizer states; key: typed key [] (iteration n uses fold_in(key, n)).
  """
  step: jax.Array
  policy_params: Any
  policy_opt_state: Any
  disc_params: Any
  disc_opt_state: Any
  key: jax.Array


@dataclasses.dataclass(frozen=True)
class GailSpec:
  """Every static setting of the jitted iteration (hashable: it keys the compiled-function cache)."""
  model: ModelConfig
  disc: disc_lib.DiscConfig
  rollout: RolloutConfig
  # two fields, as the two optimizers: each belongs to one stage, which `stage_specs` keeps whole
  disc_loss: DiscLossConfig      # the discriminator stage's: its loss, rewards, GAE
  policy_loss: PolicyLossConfig  # the policy stage's: PPO + value + BC
  policy_optim: optim.OptimConfig
  disc_optim: optim.OptimConfig
  heading_threshold: float = 1.5
  bc_noise_k: int = 1                # the BC term's noisy tokenization (gail.bc_token_noise_k; 1: off)
  bc_noise_temperature: float = 0.2

  @classmethod
  def from_config(cls, config: ml_collections.ConfigDict) -> "GailSpec":
    g = config.gail
    try:
      return cls(model=ModelConfig.from_config(config.model), disc=disc_lib.DiscConfig.from_config(config.disc),
                 rollout=RolloutConfig.from_config(config.rollout),
                 disc_loss=DiscLossConfig.from_config(g), policy_loss=PolicyLossConfig.from_config(g),
                 policy_optim=optim.OptimConfig.from_config(g.policy_optim, int(g.num_iterations)),
                 disc_optim=optim.OptimConfig.from_config(g.disc_optim, int(g.num_iterations)),
                 heading_threshold=float(config.tokens.heading_threshold),
                 bc_noise_k=int(g.get("bc_token_noise_k", 1)),
                 bc_noise_temperature=float(g.get("bc_token_noise_temperature", 0.2)))
    except (ValueError, TypeError) as e:
      raise UserError(f"config: {e}") from None


def policy_tx(spec: GailSpec) -> optax.GradientTransformation:
  """The policy's AdamW; with a frozen map encoder its params get exactly zero updates (no decay)."""
  tx = optim.make_optimizer(spec.policy_optim)
  if spec.policy_loss.unfreeze_map:
    return tx
  labels = lambda params: {k: jax.tree.map(lambda _: "frozen" if k == "map_encoder" else "train", v)
                           for k, v in params.items()}
  return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def disc_tx(spec: GailSpec) -> optax.GradientTransformation:
  return optim.make_optimizer(spec.disc_optim)


def init_state(policy_params, disc_params, spec: GailSpec, key) -> GailState:
  """Pure: both optimizer states initialised, step 0."""
  return GailState(step=jnp.zeros((), jnp.int32), policy_params=policy_params,
                   policy_opt_state=policy_tx(spec).init(policy_params), disc_params=disc_params,
                   disc_opt_state=disc_tx(spec).init(disc_params), key=key)


# ----------------------------------------------------------------------------------------------
# The iteration (pure; jitted by `make_iteration_fn`).

def _mean_std(x, mask):
  m = ppo.masked_mean(x, mask)
  return m, jnp.sqrt(ppo.masked_mean((x - m) ** 2, mask))


def score_stats(expert: gb.Scores, policy: gb.Scores) -> dict:
  """disc/* score statistics (sigmoid of the logits, over valid agent steps / pairs)."""
  out = {}
  for who, s in (("expert", expert), ("policy", policy)):
    out[f"disc/{who}_scene_mean"], out[f"disc/{who}_scene_std"] = _mean_std(jax.nn.sigmoid(s.scene_logit), s.valid)
    if s.inter_logit is not None:
      out[f"disc/{who}_inter_mean"], out[f"disc/{who}_inter_std"] = _mean_std(jax.nn.sigmoid(s.inter_logit),
                                                                              s.pair_mask)
  out["disc/policy_score_mean"] = out["disc/policy_scene_mean"]
  out["disc/policy_score_std"] = out["disc/policy_scene_std"]
  return out


def iteration_keys(state_key, step):
  """(rollout key, gradient-penalty key) of iteration `step`: fold_in(key, step), split."""
  k_roll, k_gp = jax.random.split(jax.random.fold_in(state_key, step))
  return k_roll, k_gp


def collect(policy_params, batch, table: agent_tok.VocabTable, key, *, spec: GailSpec) -> gb.SceneData:
  """Stage 1: rollouts of the current policy on the batch and the GAIL inputs of each scene."""
  return collect_with_rollouts(policy_params, batch, table, key, spec=spec)[0]


def collect_with_rollouts(policy_params, batch, table: agent_tok.VocabTable, key, *, spec: GailSpec
                          ) -> tuple[gb.SceneData, rollout_lib.RolloutOutput]:
  """`collect`, and the rollouts themselves (their 10 Hz poses: what `score_batch` returns)."""
  model = SmartPolicy(spec.model)
  scenes = batch.scene
  ro = rollout_lib.rollout(policy_params, model, scenes, rollout_lib.scene_keys(key, scenes.scenario_index),
                           spec.rollout, table)
  if spec.bc_noise_k > 1:  # fold_in: the rollout keys stay those of runs without BC noise
    keys = jax.random.split(jax.random.fold_in(key, 0xBC), scenes.scenario_index.shape[0])
    data = jax.vmap(lambda s, r, ok, k: gb.prepare_scene(
        policy_params, model, table, s, r, ok, spec.heading_threshold,
        bc_noise=agent_tok.TokenNoise(k, spec.bc_noise_k, spec.bc_noise_temperature)))(scenes, ro, batch.mask, keys)
  else:
    data = jax.vmap(lambda s, r, ok: gb.prepare_scene(policy_params, model, table, s, r, ok,
                                                      spec.heading_threshold))(scenes, ro, batch.mask)
  return data, ro


def disc_update(disc_params, disc_opt_state, data: gb.SceneData, key, *, spec: GailSpec, limit=None):
  """Stages 2-3: one discriminator update; rewards from the scores before it, GAE.

  limit: None, or the discriminator's neighbour cap as an i32 scalar (`disc.runtime_k`).

  Returns (disc_params, disc_opt_state, advantages, returns [S, R, A, D], metrics, scored):
  scored = {"reward": the agent reward r [S, R, A, D], "policy": the rollouts' `gb.Scores`}, both
  from the discriminator before its update (what the figures colour agents by)."""
  disc = disc_lib.make_discriminator(spec.disc, spec.model)
  lc = spec.disc_loss
  (d_loss, d_aux), d_grads = jax.value_and_grad(gb.disc_loss, has_aux=True)(disc_params, disc, data, lc, key,
                                                                            limit)
  d_updates, d_opt = disc_tx(spec).update(d_grads, disc_opt_state, disc_params)
  disc_params = optax.apply_updates(disc_params, d_updates)

  r_agent, r_social = gb.rewards(d_aux["policy"], data.policy, lc)
  valid = data.valid_policy
  adv, ret = gae_lib.gae(r_social, data.old_value, jnp.zeros(valid.shape[:-1], jnp.float32), valid,
                         lc.gamma, lc.gae_lambda)
  if lc.normalize_advantages:
    adv = ppo.normalize_advantages(adv, valid)
  adv, ret = jax.lax.stop_gradient(adv), jax.lax.stop_gradient(ret)

  metrics = score_stats(d_aux["expert"], d_aux["policy"])
  r_mean, r_std = _mean_std(r_social, valid)
  metrics.update({
      "disc/loss": d_loss, "disc/bce": d_aux["bce"], "disc/gp": d_aux["gp"], "disc/grad_norm": optax.tree.norm(d_grads),
      "reward/mean": r_mean, "reward/std": r_std, "reward/agent_mean": ppo.masked_mean(r_agent, valid),
  })
  for k in ("scene_loss", "inter_loss"):
    if k in d_aux:
      metrics[f"disc/{k}"] = d_aux[k]
  return disc_params, d_opt, adv, ret, metrics, {"reward": r_agent, "policy": d_aux["policy"]}


def policy_update(policy_params, policy_opt_state, data: gb.SceneData, adv, ret, *, spec: GailSpec):
  """Stage 4: one PPO + value + BC update of the policy. Returns (params, opt_state, metrics)."""
  model = SmartPolicy(spec.model)
  (p_loss, p_aux), p_grads = jax.value_and_grad(gb.policy_loss, has_aux=True)(
      policy_params, model, data, adv, ret, spec.policy_loss, spec.rollout)
  p_updates, p_opt = policy_tx(spec).update(p_grads, policy_opt_state, policy_params)
  policy_params = optax.apply_updates(policy_params, p_updates)
  metrics = {
      "ppo/clip_fraction": p_aux["clip_fraction"], "ppo/approx_kl": p_aux["approx_kl"],
      "ppo/entropy": p_aux["entropy"], "ppo/value_loss": p_aux["value_loss"], "ppo/policy_loss": p_aux["policy_loss"],
      "ppo/loss": p_loss, "ppo/grad_norm": optax.tree.norm(p_grads), "bc/loss": p_aux["bc_loss"],
      "ppo/num_steps": jnp.sum(data.valid_policy.astype(jnp.float32)),
  }
  return policy_params, p_opt, metrics


def gail_iteration(state: GailState, batch, table: agent_tok.VocabTable, *, spec: GailSpec, disc_steps: int = 1,
                   train_policy: bool = True) -> tuple[GailState, dict]:
  """One fine-tuning iteration on a batch (loader `Batch`: scene [S, ...], mask [S]): the four
  stages in order, as one pure function (`make_iteration_fn` jits the stages separately).

  disc_steps: discriminator updates on the batch (the rewards come from the scores before the
  last); train_policy=False: a warm-up iteration, the discriminator alone learns."""
  k_roll, k_gp = iteration_keys(state.key, state.step)
  data = collect(state.policy_params, batch, table, k_roll, spec=spec)
  disc_params, d_opt = state.disc_params, state.disc_opt_state
  for _ in range(disc_steps):
    disc_params, d_opt, adv, ret, metrics, _ = disc_update(disc_params, d_opt, data, k_gp, spec=spec)
  policy_params, p_opt, p_metrics = state.policy_params, state.policy_opt_state, {}
  if train_policy:
    policy_params, p_opt, p_metrics = policy_update(policy_params, p_opt, data, adv, ret, spec=spec)
  new_state = state.replace(step=state.step + 1, policy_params=policy_params, policy_opt_state=p_opt,
                            disc_params=disc_params, disc_opt_state=d_opt)
  return new_state, {**metrics, **p_metrics}


def neighbour_limit(spec: GailSpec) -> int:
  """The runtime neighbour cap the discriminator stage gets: k_neighbours (<= 0: no cap)."""
  k = int(spec.disc.k_neighbours)
  return k if k > 0 else int(np.iinfo(np.int32).max)


def stage_specs(spec: GailSpec) -> tuple[GailSpec, GailSpec, GailSpec]:
  """(collect, disc_update, policy_update) specs: `spec` with the fields a stage never reads reset
  to one canonical value; with `disc.runtime_k` the discriminator's k_neighbours too (the stage
  gets it at run time, `neighbour_limit`). Keyed by what they read only, fine-tunes that differ in
  the discriminator alone (DecompGAIL, PS-GAIL with any K) share the compiled rollout and policy update."""
  canon_disc = disc_lib.DiscConfig()
  canon_dl, canon_pl = DiscLossConfig(), PolicyLossConfig()
  canon_opt = optim.OptimConfig()
  canon_heading = GailSpec.__dataclass_fields__["heading_threshold"].default
  canon_noise = {f: GailSpec.__dataclass_fields__[f].default for f in ("bc_noise_k", "bc_noise_temperature")}
  c = dataclasses.replace(spec, disc=canon_disc, disc_loss=canon_dl, policy_loss=canon_pl, policy_optim=canon_opt,
                          disc_optim=canon_opt)
  disc = dataclasses.replace(spec.disc, k_neighbours=0) if spec.disc.runtime_k else spec.disc
  # a policy-backbone discriminator is built from config.model: the stage reads it then
  d_model = spec.model if spec.disc.backbone == "policy" else ModelConfig()
  d = dataclasses.replace(spec, model=d_model, rollout=RolloutConfig(), disc=disc, policy_loss=canon_pl,
                          policy_optim=canon_opt, heading_threshold=canon_heading, **canon_noise)
  p = dataclasses.replace(spec, disc=canon_disc, disc_loss=canon_dl, disc_optim=canon_opt,
                          heading_threshold=canon_heading, **canon_noise)
  return c, d, p


@functools.lru_cache(maxsize=16)
def _stage_fn(stage: str, spec: GailSpec, mesh: jax.sharding.Mesh, fast_compile: bool):
  rep, data = mesh_lib.replicated(mesh), mesh_lib.batch_sharded(mesh)
  opts = compiler_options(fast_compile)  # the disc and policy stages train: XLA's default level
  if stage == "collect":
    def collect_stage(params, batch, table, key, step):  # the loop drops the rollouts, `score_batch` keeps them
      return collect_with_rollouts(params, batch, table, iteration_keys(key, step)[0], spec=spec)
    # mostly the rollout: XLA CPU level 2 compiles it faster at the same speed (xla_options)
    return jax.jit(collect_stage, in_shardings=(rep, data, rep, rep, rep), out_shardings=data,
                   compiler_options=rollout_compiler_options(fast_compile))
  if stage == "disc":
    def disc_stage(params, opt_state, d, key, step, limit):
      return disc_update(params, opt_state, d, iteration_keys(key, step)[1], spec=spec,
                         limit=limit if spec.disc.runtime_k else None)
    return jax.jit(disc_stage, in_shardings=(rep, rep, data, rep, rep, rep),
                   out_shardings=(rep, rep, data, data, rep, data),
                   donate_argnums=(0, 1), compiler_options=opts)
  def policy_stage(params, opt_state, d, adv, ret, step):
    p, o, m = policy_update(params, opt_state, d, adv, ret, spec=spec)
    return p, o, step + 1, m
  return jax.jit(policy_stage, in_shardings=(rep, rep, data, data, data, rep), out_shardings=(rep, rep, rep, rep),
                 donate_argnums=(0, 1), compiler_options=opts)


def _stage_fns(spec: GailSpec, mesh: jax.sharding.Mesh, fast_compile: bool):
  """(collect, disc, policy): the jitted stages of `spec`'s iteration, each under its stage spec."""
  return tuple(_stage_fn(name, s, mesh, fast_compile) for name, s in zip(("collect", "disc", "policy"),
                                                                          stage_specs(spec)))


def _limit(spec: GailSpec, mesh: jax.sharding.Mesh):
  return jax.device_put(jnp.int32(neighbour_limit(spec)), mesh_lib.replicated(mesh))


def make_iteration_fn(spec: GailSpec, mesh: jax.sharding.Mesh, fast_compile: bool = False):
  """`gail_iteration` over the mesh: run(state, batch, table, disc_steps=1, train_policy=True) ->
  (state, metrics), as three jitted stages (collect, discriminator update, policy update).

  Batch sharded on 'data' (S a multiple of the mesh size), state and table replicated, the
  state's params and optimizer states donated. Stages are cached per (their spec, mesh,
  fast_compile), so runs in one process that share a stage's settings compile it once.
  fast_compile: XLA backend optimisation level 0 (CPU: about half the compile time, slower
  steps; for smoke runs and tests)."""
  f_collect, f_disc, f_policy = _stage_fns(spec, mesh, fast_compile)
  limit = _limit(spec, mesh)
  f_advance = jax.jit(lambda step: step + 1, out_shardings=mesh_lib.replicated(mesh))

  def run(state: GailState, batch, table, disc_steps: int = 1, train_policy: bool = True):
    data, _ = f_collect(state.policy_params, batch, table, state.key, state.step)
    disc_params, d_opt = state.disc_params, state.disc_opt_state
    for _ in range(disc_steps):
      disc_params, d_opt, adv, ret, metrics, _ = f_disc(disc_params, d_opt, data, state.key, state.step, limit)
    if not train_policy:  # a warm-up iteration: the policy and its optimizer stay as they are
      return state.replace(step=f_advance(state.step), disc_params=disc_params, disc_opt_state=d_opt), metrics
    policy_params, p_opt, step, p_metrics = f_policy(state.policy_params, state.policy_opt_state, data, adv, ret,
                                                     state.step)
    new = state.replace(step=step, policy_params=policy_params, policy_opt_state=p_opt, disc_params=disc_params,
                        disc_opt_state=d_opt)
    return new, {**metrics, **p_metrics}

  return run


def lower_stages(spec: GailSpec, mesh: jax.sharding.Mesh, state, batch, table, fast_compile: bool = False) -> dict:
  """The three stages of `make_iteration_fn` traced and lowered for these inputs, unrun:
  {"collect" | "disc" | "policy": jax.stages.Lowered}, for `compile_ahead.compile_all`.

  state / batch / table: concrete or abstract (`jax.ShapeDtypeStruct` trees with the shardings the
  loop's values will have); each stage's inputs are its predecessor's output shapes."""
  f_c, f_d, f_p = _stage_fns(spec, mesh, fast_compile)
  t_c = f_c.trace(state.policy_params, batch, table, state.key, state.step)
  data = t_c.out_info[0]
  limit = jax.ShapeDtypeStruct((), jnp.int32, sharding=mesh_lib.replicated(mesh))
  t_d = f_d.trace(state.disc_params, state.disc_opt_state, data, state.key, state.step, limit)
  adv, ret = t_d.out_info[2], t_d.out_info[3]
  t_p = f_p.trace(state.policy_params, state.policy_opt_state, data, adv, ret, state.step)
  return {"collect": t_c.lower(), "disc": t_d.lower(), "policy": t_p.lower()}


def abstract_batch(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh):
  """The loader's training batch as the loop places it: `Batch` of ShapeDtypeStructs [S, ...] on 'data'."""
  from decompgail_jax.data.loader import Batch
  S, sh = int(config.gail.global_batch), mesh_lib.batch_sharded(mesh)
  return Batch(scene=scene_lib.abstract_scene(config.data, S, sh), mask=jax.ShapeDtypeStruct((S,), np.bool_, sharding=sh))


def precompile(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh | None = None,
               workers: int = 1) -> dict[str, float]:
  """Compiles the iteration's three stages for `config` before any data or checkpoint exists (e.g.
  in a background thread while BC trains on an accelerator), so `train_and_evaluate(config, ...)`
  in this process starts at once; stages shared with runs compiled before are free. Returns
  compile seconds per stage. workers: stages compiled at once (on 2 CPU cores 2 was no faster than
  1, `bin/benchmark gail_compile`: XLA's CPU compiler already uses both)."""
  from decompgail_jax import compile_ahead
  mesh = mesh_lib.make_mesh() if mesh is None else mesh
  spec, table, abstract = abstract_inputs(config, mesh)
  lowered = lower_stages(spec, mesh, abstract, abstract_batch(config, mesh), table, bool(config.gail.fast_compile))
  return compile_ahead.compile_all(lowered, workers)


def abstract_inputs(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh):
  """(GailSpec, the vocabulary table on the mesh, the abstract `GailState`) of a fine-tune's config, from
  the config alone (no data, no checkpoint): what `lower_stages` needs besides the batch."""
  from decompgail_jax.train.smart_task import load_vocabulary
  spec = GailSpec.from_config(config)
  vocab = load_vocabulary(config.tokens)
  table = jax.device_put(agent_tok.vocab_table(vocab), mesh_lib.replicated(mesh))
  _, abstract = initial_state(config, spec, None, table, vocab.content_hash, mesh)
  return spec, table, abstract


# ----------------------------------------------------------------------------------------------
# Set-up helpers.

def template_inputs(config: ml_collections.ConfigDict, table: agent_tok.VocabTable, hidden: int):
  """Inputs of one scene at the configured sizes, as shapes only (`jax.ShapeDtypeStruct` trees):
  (map tokens, MapFeatures, AgentInputs), for `eval_shape`-based inits. Traced, never run: run
  eagerly, tokenizing a zero scene costs ~180 small compiles (~20 s on CPU)."""
  def build():
    scene = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), scene_lib.abstract_scene(config.data))
    tokens = agent_tok.tokenize_scene(scene, table)
    mt = map_tok.map_tokens(scene)
    M = mt.pos.shape[0]
    mf = MapFeatures(feat=jnp.zeros((M, hidden), jnp.float32), pos=mt.pos, theta=mt.theta, mask=mt.mask)
    return mt, mf, agent_inputs(tokens, table, scene.agent_shape)

  return jax.eval_shape(build)


def _check_like(got, want, where: str) -> None:
  """Same tree paths and shapes, else a one-line UserError naming the first difference."""
  g = {jax.tree_util.keystr(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(got)[0]}
  w = {jax.tree_util.keystr(p): tuple(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(want)[0]}
  for k in sorted(set(g) | set(w)):
    if g.get(k) != w.get(k):
      raise UserError(f"{where}: parameter {k} has shape {g.get(k)} but config.model wants {w.get(k)} "
                      f"(make config.model match the BC run's)")


@functools.lru_cache(maxsize=4)
def _eval_rollout_fn(model_cfg: ModelConfig, rcfg: RolloutConfig, mesh):
  return rollout_lib.make_rollout_fn(SmartPolicy(model_cfg), rcfg, mesh)


def load_eval_scenes(cache: str, num: int, batch: int) -> list:
  """The first `num` real scenes of a validation cache (numpy Scenes, a fixed subset)."""
  from decompgail_jax.data.loader import SceneLoader
  out = []
  for b in SceneLoader(cache, batch, train=False, device_put=False, read_threads=1, device_prefetch=0):
    for i in np.flatnonzero(np.asarray(b.mask)):
      out.append(jax.tree.map(lambda a, i=i: np.asarray(a[i]), b.scene))
      if len(out) >= num:
        return out
  return out


def evaluate_policy(params, spec_model: ModelConfig, rcfg: RolloutConfig, table, scenes: list, mesh, seed: int,
                    batch: int, threads: int = 1) -> dict[str, float]:
  """WOSAC metrics (JAX) of the policy's rollouts on `scenes`: {"eval/<field>": value}.

  threads: rollout batches at once (`sim.batches.map_batches`; the same rollouts either way)."""
  from decompgail_jax.metrics import evaluate as ev
  from decompgail_jax.metrics.wosac import Rollouts
  from decompgail_jax.sim.batches import map_batches
  run = _eval_rollout_fn(spec_model, rcfg, mesh)
  n = mesh.size
  bs = max(n, (batch // n) * n)
  key = jax.random.key(seed)

  def one(part):
    sb = mesh_lib.shard_batch(jax.tree.map(lambda *a: np.stack(a), *part), mesh)
    out = jax.device_get(run(params, sb, rollout_lib.scene_keys(key, sb.scenario_index), table))
    return [Rollouts(x=out.x[i], y=out.y[i], z=out.z[i], heading=out.heading_10hz[i]) for i in range(len(part))]

  rolls = map_batches(one, scenes, bs, threads)
  res = ev.evaluate_rollouts(scenes, rolls, "2025", scenario_ids=[str(int(s.scenario_index)) for s in scenes])
  m = {f"eval/{k}": float(v) for k, v in res["aggregate"].items()}
  m.update({f"eval/{k}": float(v) for k, v in res["buckets"].items()})
  return m


# ----------------------------------------------------------------------------------------------
# The loop.

@dataclasses.dataclass(frozen=True)
class GailResult:
  """How a run ended: the state, iterations done, the stopping signal (None: finished or
  `max_iterations` reached), the last logged metrics and the checkpoint directory."""
  state: Any
  iteration: int
  stopped_by: int | None
  last_metrics: dict
  checkpoint_dir: str


def _check_finite(m: dict, it: int, ckpt: checkpointing.Checkpointer) -> None:
  bad = {k: v for k, v in m.items() if k in ("disc/loss", "ppo/loss", "ppo/grad_norm", "disc/grad_norm")
         and not math.isfinite(float(v))}
  if bad:
    last = ckpt.latest_step()
    where = f"last good checkpoint: step {last} in {ckpt.directory}" if last is not None else "no checkpoint yet"
    raise TrainingDivergedError(f"non-finite {', '.join(f'{k}={v}' for k, v in bad.items())} at iteration {it}; "
                                f"stopped without saving; {where} (lower gail.policy_optim.learning_rate)")


def initial_state(config, spec: GailSpec, init: str | None, table, vocab_hash: str, mesh) -> tuple[GailState, Any]:
  """(state from the BC checkpoint `init` + a fresh discriminator, abstract state) on the mesh.

  With disc.backbone "policy" the discriminator's backbone starts as the BC policy's agent decoder."""
  model = SmartPolicy(spec.model)
  disc = disc_lib.make_discriminator(spec.disc, spec.model)
  mt, mf, inp = template_inputs(config, table, spec.model.hidden_dim)
  p_shapes = param_shapes(model, mt, inp)
  d_shapes = disc_lib.param_shapes(disc, mf, inp)
  key = jax.random.key(int(config.gail.seed))
  abstract = jax.eval_shape(lambda p, d, k: init_state(p, d, spec, k), p_shapes, d_shapes, key)
  rep = mesh_lib.replicated(mesh)
  abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=rep), abstract)
  if init is None:
    return None, abstract
  pparams = checkpointing.restore_params(init, config.gail.init_step, vocab_hash=vocab_hash)
  _check_like(pparams, p_shapes, f"{init}")
  dparams = disc_lib.init_params(disc, int(config.gail.seed), mf, inp)
  if spec.disc.backbone == "policy":  # PS-GAIL as the paper builds it: the BC policy's decoder + a new head
    from decompgail_jax.models.policy_discriminator import init_from_policy
    dparams = init_from_policy(dparams, pparams)  # shapes agree: _check_like passed
  pparams, dparams = jax.device_put((pparams, dparams), rep)
  state = jax.jit(lambda p, d, k: init_state(p, d, spec, k), out_shardings=rep)(pparams, dparams, key)
  return state, abstract


def check_gail_config(g: ml_collections.ConfigDict) -> None:
  """Impossible `gail.*` values are a one-line config error naming the field, before any work."""
  for name, low in (("num_iterations", 1), ("global_batch", 1), ("log_every", 1), ("checkpoint_every", 1),
                    ("keep", 1), ("eval_every", 0), ("disc_steps", 1), ("disc_warmup_iterations", 0)):
    if name in g and int(g[name]) < low:
      raise UserError(f"config: gail.{name}={g[name]}: must be >= {low}")
  if int(g.get("disc_warmup_iterations", 0)) >= int(g.get("num_iterations", 1)):
    raise UserError(f"config: gail.disc_warmup_iterations={g.disc_warmup_iterations}: must be < "
                    f"gail.num_iterations={g.num_iterations} (the warm-up is part of the run)")
  for section in ("policy_optim", "disc_optim"):
    lr = float(g[section].learning_rate) if section in g else 1.0
    if not (lr > 0 and math.isfinite(lr)):  # NaN fails `> 0` too
      raise UserError(f"config: gail.{section}.learning_rate={lr}: must be a finite number > 0")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, init: str | None = None,
                       mesh: jax.sharding.Mesh | None = None, stop: StopSignals | None = None,
                       max_iterations: int | None = None, desc: str = "gail",
                       allow_config_change: bool = False) -> GailResult:
  """Fine-tunes (or resumes) in `workdir`: checkpoints, metrics.jsonl, tb/ and a progress bar (`desc`).

  init: a BC workdir / checkpoint dir (needed unless `workdir` already has a checkpoint, which
  wins). max_iterations: stop (with a checkpoint) after this many iterations of this call.
  A resume under other training settings than the checkpoint's is a one-line error unless
  `allow_config_change` (`resume_guard`). One run per workdir (`workdir_lock`, held by the first
  JAX process)."""
  check_gail_config(config.gail)
  with workdir_lock.locked(workdir, enabled=jax.process_index() == 0):
    return _train_and_evaluate(config, workdir, init, mesh, stop, max_iterations, desc, allow_config_change)


def _train_and_evaluate(config, workdir, init, mesh, stop, max_iterations, desc,
                        allow_config_change=False) -> GailResult:
  from decompgail_jax.data.loader import SceneLoader
  from decompgail_jax.train.smart_task import load_vocabulary

  g = config.gail
  mesh = mesh_lib.make_mesh() if mesh is None else mesh
  mesh_lib.per_device_batch(int(g.global_batch), 1, mesh.size)
  spec = GailSpec.from_config(config)
  vocab = load_vocabulary(config.tokens)
  if spec.model.vocab_size != vocab.size:
    raise UserError(f"config: model.vocab_size={spec.model.vocab_size} but the vocabulary has {vocab.size} tokens")
  table = jax.device_put(agent_tok.vocab_table(vocab), mesh_lib.replicated(mesh))
  ckpt = checkpointing.Checkpointer(workdir, config=config, vocab_hash=vocab.content_hash, keep=int(g.keep),
                                    keep_best=1, best_metric="eval/metametric", best_mode="max")
  try:
    latest = ckpt.latest_step()
    if latest is not None:
      changes = resume_guard.check_resume(ckpt.read_config(latest), config, resume_guard.GAIL_FREE,
                                          allow=allow_config_change, where=workdir)
      _, abstract = initial_state(config, spec, None, table, vocab.content_hash, mesh)
      state = ckpt.restore(latest, abstract, vocab_hash=vocab.content_hash)
      if changes and jax.process_index() == 0:
        print(f"train_gail: resumed with changed settings: {'; '.join(changes)}", file=sys.stderr)
      _log.info("resumed from %s/%d", ckpt.directory, latest)
    else:
      if not init:
        raise UserError(f"{workdir}: no GAIL checkpoint to resume; pass --init BC_WORKDIR to start from BC")
      state, _ = initial_state(config, spec, init, table, vocab.content_hash, mesh)
    return _loop(config, spec, state, table, ckpt, mesh, workdir, stop, max_iterations, SceneLoader, desc)
  finally:
    ckpt.close()


def _loop(config, spec, state, table, ckpt, mesh, workdir, stop, max_iterations, SceneLoader, desc) -> GailResult:
  g = config.gail
  it = int(jax.device_get(state.step))
  num = int(g.num_iterations)
  end = num if max_iterations is None else min(num, it + int(max_iterations))
  step_fn = make_iteration_fn(spec, mesh, bool(g.fast_compile))
  warmup, disc_steps = int(g.get("disc_warmup_iterations", 0)), int(g.get("disc_steps", 1))
  lcfg = config.data.loader
  loader = SceneLoader(g.train_cache, int(g.global_batch), seed=int(g.seed), train=True, device_put=False,
                       start_batch=it, read_threads=lcfg.read_threads, read_buffer=lcfg.read_buffer,
                       device_prefetch=lcfg.device_prefetch, worker_count=lcfg.worker_count)
  eval_scenes = None
  if int(g.eval_every) > 0 and g.eval_cache:
    eval_scenes = load_eval_scenes(g.eval_cache, int(g.eval_num_scenes), int(g.eval_batch))
  eval_rcfg = RolloutConfig.from_config(config.eval_rollout)
  logger = metrics_log.MetricsLogger(workdir, num, it, tensorboard=g.tensorboard, progress=g.progress, desc=desc)
  stop = StopSignals() if stop is None else stop
  stopped_by, last = None, {}
  batches = iter(loader)
  try:
    with stop:
      while it < end:
        t0 = time.perf_counter()
        batch = mesh_lib.shard_batch(next(batches), mesh)
        state, m = step_fn(state, batch, table, disc_steps, it >= warmup)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        it += 1
        _check_finite(m, it, ckpt)
        m["steps_per_sec"] = 1.0 / max(time.perf_counter() - t0, 1e-9)
        logger.advance()
        stop_now = stop.stop_requested()
        final = it == num
        eval_m = None
        if eval_scenes and (it % int(g.eval_every) == 0 or final):
          eval_m = evaluate_policy(state.policy_params, spec.model, eval_rcfg, table, eval_scenes, mesh,
                                   int(g.eval_seed), int(g.eval_batch), int(g.get("eval_threads", 1)))
          logger.write(it, eval_m)
          last.update(eval_m)
        if it % int(g.log_every) == 0 or final or stop_now:
          logger.write(it, m)
          last.update(m)
        if it % int(g.checkpoint_every) == 0 or it == end or eval_m is not None or stop_now:
          ckpt.save(it, state, metrics=eval_m)
        if stop_now:
          stopped_by = stop.received if stop.received is not None else int(signal.SIGTERM)
          logger.message(f"gail: stopped by signal {stopped_by} at iteration {it}; checkpoint in {ckpt.directory}")
          break
    ckpt.wait()
  finally:
    logger.close()
  return GailResult(state=state, iteration=it, stopped_by=stopped_by, last_metrics=last, checkpoint_dir=ckpt.directory)


# ----------------------------------------------------------------------------------------------
# Research code.

@dataclasses.dataclass(frozen=True)
class GailRun:
  """A restored GAIL run: its config and spec, the modules, the vocabulary table and both params."""
  config: ml_collections.ConfigDict
  spec: GailSpec
  model: SmartPolicy
  disc: Any
  table: agent_tok.VocabTable
  policy_params: Any
  disc_params: Any
  step: int
  state: GailState | None = None
  mesh: jax.sharding.Mesh | None = None


def load_run(workdir: str, step: int | None = None, mesh: jax.sharding.Mesh | None = None) -> GailRun:
  """Restores a bin/train_gail workdir's checkpoint (default: the latest), replicated on `mesh`
  (default: the first local device; pass the training mesh to reuse its compiled stages)."""
  from decompgail_jax.train.smart_task import load_vocabulary

  ckpt = checkpointing.Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    step = ckpt.latest_step() if step is None else int(step)
    if step is None:
      raise UserError(f"{workdir}: no GAIL checkpoint found")
    config = ml_collections.ConfigDict(ckpt.read_config(step))
    spec = GailSpec.from_config(config)
    vocab = load_vocabulary(config.tokens)
    table = agent_tok.vocab_table(vocab)
    mesh = mesh_lib.make_mesh(jax.local_devices()[:1]) if mesh is None else mesh
    _, abstract = initial_state(config, spec, None, table, vocab.content_hash, mesh)
    state = ckpt.restore(step, abstract, vocab_hash=vocab.content_hash)
  finally:
    ckpt.close()
  return GailRun(config=config, spec=spec, model=SmartPolicy(spec.model),
                 disc=disc_lib.make_discriminator(spec.disc, spec.model),
                 table=jax.device_put(table, mesh_lib.replicated(mesh)), policy_params=state.policy_params,
                 disc_params=state.disc_params, step=step, state=state, mesh=mesh)


def score_batch(run: GailRun, batch, key, step: int = 0) -> tuple[rollout_lib.RolloutOutput, dict]:
  """Rollouts of a restored run's policy on `batch` (a host loader `Batch` of `gail.global_batch`
  scenes; padding scenes masked) with their per-agent rewards and discriminator scores, by the
  run's own collect and discriminator stages: the programs of its training iteration, so a
  process that trained it on the same mesh compiles nothing new. The discriminator update the
  stage also computes is discarded.

  key, step: as the iteration's (`iteration_keys(key, step)`): with the run's state key, its step
  and that step's training batch, the scores are the ones iteration step + 1 trained on.
  Returns (RolloutOutput [S, R, ...], {"reward": f32 [S, R, A, D], "policy": `gb.Scores`})."""
  f_c, f_d, _ = _stage_fns(run.spec, run.mesh, bool(run.config.gail.get("fast_compile", False)))
  rep = mesh_lib.replicated(run.mesh)
  key, step = jax.device_put((key, jnp.asarray(step, jnp.int32)), rep)
  batch = mesh_lib.shard_batch(batch, run.mesh)
  data, ro = f_c(run.policy_params, batch, run.table, key, step)
  # The stage donates the discriminator's params and optimizer state: give it copies.
  params, opt = jax.tree.map(jnp.copy, (run.disc_params, run.state.disc_opt_state))
  return ro, f_d(params, opt, data, key, step, _limit(run.spec, run.mesh))[-1]
