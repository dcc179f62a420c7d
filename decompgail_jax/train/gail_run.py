"""Research code over a finished or running fine-tune: restore its run (`load_run`) and score a batch
with its own stages (`score_batch`)."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from decompgail_jax.errors import UserError
from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.sim import rollout as rollout_lib
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import checkpointing, mesh as mesh_lib
from decompgail_jax.train.gail_init import initial_state
from decompgail_jax.train.gail_spec import GailSpec, GailState
from decompgail_jax.train.gail_stages import device_limit, stage_fns
from decompgail_jax.train.smart_task import load_vocabulary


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
  f_c, f_d, _ = stage_fns(run.spec, run.mesh, bool(run.config.gail.get("fast_compile", False)))
  rep = mesh_lib.replicated(run.mesh)
  key, step = jax.device_put((key, jnp.asarray(step, jnp.int32)), rep)
  batch = mesh_lib.shard_batch(batch, run.mesh)
  data, ro = f_c(run.policy_params, batch, run.table, key, step)
  # The stage donates the discriminator's params and optimizer state: give it copies.
  params, opt = jax.tree.map(jnp.copy, (run.disc_params, run.state.disc_opt_state))
  return ro, f_d(params, opt, data, key, step, device_limit(run.spec, run.mesh))[-1]
