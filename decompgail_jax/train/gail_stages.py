"""The GAIL iteration jitted as three stages over a ('data',) mesh, cached per stage spec; their lowering
and ahead-of-time compilation from the config alone (`precompile`)."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from decompgail_jax import compile_ahead
from decompgail_jax.data import scene as scene_lib
from decompgail_jax.data.loader import Batch
from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.train import mesh as mesh_lib, optim
from decompgail_jax.train.gail_init import abstract_inputs
from decompgail_jax.train.gail_spec import GailSpec, GailState
from decompgail_jax.train.gail_step import collect_with_rollouts, disc_update, iteration_keys, policy_update
from decompgail_jax.xla_options import compiler_options, rollout_compiler_options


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


def stage_fns(spec: GailSpec, mesh: jax.sharding.Mesh, fast_compile: bool):
  """(collect, disc, policy): the jitted stages of `spec`'s iteration, each under its stage spec."""
  return tuple(_stage_fn(name, s, mesh, fast_compile) for name, s in zip(("collect", "disc", "policy"),
                                                                          stage_specs(spec)))


def device_limit(spec: GailSpec, mesh: jax.sharding.Mesh) -> jax.Array:
  """`neighbour_limit` as the replicated i32 [] the discriminator stage takes."""
  return jax.device_put(jnp.int32(neighbour_limit(spec)), mesh_lib.replicated(mesh))


def make_iteration_fn(spec: GailSpec, mesh: jax.sharding.Mesh, fast_compile: bool = False):
  """`gail_iteration` over the mesh: run(state, batch, table, disc_steps=1, train_policy=True) ->
  (state, metrics), as three jitted stages (collect, discriminator update, policy update).

  Batch sharded on 'data' (S a multiple of the mesh size), state and table replicated, the
  state's params and optimizer states donated. Stages are cached per (their spec, mesh,
  fast_compile), so runs in one process that share a stage's settings compile it once.
  fast_compile: XLA backend optimisation level 0 (CPU: about half the compile time, slower
  steps; for smoke runs and tests)."""
  f_collect, f_disc, f_policy = stage_fns(spec, mesh, fast_compile)
  limit = device_limit(spec, mesh)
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
  f_c, f_d, f_p = stage_fns(spec, mesh, fast_compile)
  t_c = f_c.trace(state.policy_params, batch, table, state.key, state.step)
  data = t_c.out_info[0]
  limit = jax.ShapeDtypeStruct((), jnp.int32, sharding=mesh_lib.replicated(mesh))
  t_d = f_d.trace(state.disc_params, state.disc_opt_state, data, state.key, state.step, limit)
  adv, ret = t_d.out_info[2], t_d.out_info[3]
  t_p = f_p.trace(state.policy_params, state.policy_opt_state, data, adv, ret, state.step)
  return {"collect": t_c.lower(), "disc": t_d.lower(), "policy": t_p.lower()}


def abstract_batch(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh):
  """The loader's training batch as the loop places it: `Batch` of ShapeDtypeStructs [S, ...] on 'data'."""
  S, sh = int(config.gail.global_batch), mesh_lib.batch_sharded(mesh)
  return Batch(scene=scene_lib.abstract_scene(config.data, S, sh), mask=jax.ShapeDtypeStruct((S,), np.bool_, sharding=sh))


def precompile(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh | None = None,
               workers: int = 1) -> dict[str, float]:
  """Compiles the iteration's three stages for `config` before any data or checkpoint exists (e.g.
  in a background thread while BC trains on an accelerator), so `train_and_evaluate(config, ...)`
  in this process starts at once; stages shared with runs compiled before are free. Returns
  compile seconds per stage. workers: stages compiled at once (pays only where cores idle:
  `bin/benchmark gail_compile`)."""
  mesh = mesh_lib.make_mesh() if mesh is None else mesh
  spec, table, abstract = abstract_inputs(config, mesh)
  lowered = lower_stages(spec, mesh, abstract, abstract_batch(config, mesh), table, bool(config.gail.fast_compile))
  return compile_ahead.compile_all(lowered, workers)
