"""GAIL fine-tuning's `train_and_evaluate`: start from BC or resume, then the shared loop (`train.loop`)
over the jitted iteration, with periodic evaluation."""
from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from typing import Any, Callable, ClassVar, Iterator

import jax
import ml_collections

from decompgail_jax.data.loader import SceneLoader
from decompgail_jax.errors import UserError
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import checkpointing, loop, mesh as mesh_lib, metrics_log
from decompgail_jax.train import resume_guard, workdir_lock
from decompgail_jax.train.gail_eval import evaluate_policy, load_eval_scenes
from decompgail_jax.train.gail_init import initial_state
from decompgail_jax.train.gail_spec import GailSpec, GailState
from decompgail_jax.train.gail_stages import make_iteration_fn
from decompgail_jax.train.smart_task import load_vocabulary

_log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class GailResult:
  """How a run ended: the state, iterations done, the stopping signal (None: finished or
  `max_iterations` reached), the last logged metrics and the checkpoint directory."""
  state: Any
  iteration: int
  stopped_by: int | None
  last_metrics: dict
  checkpoint_dir: str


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
                       mesh: jax.sharding.Mesh | None = None, stop: loop.StopSignals | None = None,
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


def _train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, init: str | None,
                        mesh: jax.sharding.Mesh | None, stop: loop.StopSignals | None, max_iterations: int | None,
                        desc: str, allow_config_change: bool = False) -> GailResult:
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
    return _run(config, spec, state, table, ckpt, mesh, workdir, stop, max_iterations, desc)
  finally:
    ckpt.close()


_WORDING = loop.Wording(name="gail", unit="iteration", diverged_at=lambda it, _: f"iteration {it}",
                        diverged_hint="lower gail.policy_optim.learning_rate", no_checkpoint="no checkpoint yet",
                        saved="checkpoint in")


@dataclasses.dataclass(frozen=True)
class _GailHooks:
  """GAIL's part of `loop.run`: one iteration per step (the discriminator alone during the warm-up),
  its metrics fetched at once (steps_per_sec: that iteration's), WOSAC evaluation of the policy."""
  finite_keys: ClassVar[tuple[str, ...]] = ("disc/grad_norm", "disc/loss", "ppo/grad_norm", "ppo/loss")
  wording: ClassVar[loop.Wording] = _WORDING
  step_fn: Callable[..., tuple[GailState, dict]]  # make_iteration_fn's run
  batches: Iterator
  table: agent_tok.VocabTable
  mesh: jax.sharding.Mesh
  disc_steps: int
  warmup: int  # iterations before the first policy update
  evaluate_fn: Callable[[Any], dict[str, float]]  # policy params -> {"eval/<field>": value}

  def step(self, state: GailState, step: int, timer: metrics_log.SectionTimer) -> tuple[GailState, list[dict]]:
    t0 = time.perf_counter()
    batch = mesh_lib.shard_batch(next(self.batches), self.mesh)
    state, m = self.step_fn(state, batch, self.table, self.disc_steps, step >= self.warmup)
    m = {k: float(v) for k, v in jax.device_get(m).items()}
    m["steps_per_sec"] = 1.0 / max(time.perf_counter() - t0, 1e-9)
    return state, [m]

  def evaluate(self, state: GailState, step: int) -> dict[str, float]:
    return self.evaluate_fn(state.policy_params)

  def summarize(self, records: list[dict], step: int, sections: dict, elapsed: float) -> dict:
    return dict(records[-1])  # the logged iteration's own metrics, not a mean over the window


def _run(config: ml_collections.ConfigDict, spec: GailSpec, state: GailState, table: agent_tok.VocabTable,
         ckpt: checkpointing.Checkpointer, mesh: jax.sharding.Mesh, workdir: str, stop: loop.StopSignals | None,
         max_iterations: int | None, desc: str) -> GailResult:
  g = config.gail
  it = int(jax.device_get(state.step))
  num = int(g.num_iterations)
  end = num if max_iterations is None else min(num, it + int(max_iterations))
  lcfg = config.data.loader
  loader = SceneLoader(g.train_cache, int(g.global_batch), seed=int(g.seed), train=True, device_put=False,
                       start_batch=it, read_threads=lcfg.read_threads, read_buffer=lcfg.read_buffer,
                       device_prefetch=lcfg.device_prefetch, worker_count=lcfg.worker_count)
  eval_scenes = None
  if int(g.eval_every) > 0 and g.eval_cache:
    eval_scenes = load_eval_scenes(g.eval_cache, int(g.eval_num_scenes), int(g.eval_batch))
  eval_rcfg = RolloutConfig.from_config(config.eval_rollout)
  hooks = _GailHooks(
      step_fn=make_iteration_fn(spec, mesh, bool(g.fast_compile)), batches=iter(loader), table=table, mesh=mesh,
      disc_steps=int(g.get("disc_steps", 1)), warmup=int(g.get("disc_warmup_iterations", 0)),
      evaluate_fn=lambda params: evaluate_policy(params, spec.model, eval_rcfg, table, eval_scenes, mesh,
                                                 int(g.eval_seed), int(g.eval_batch), int(g.get("eval_threads", 1))))
  cadence = loop.Cadence(num_steps=num, log_every=int(g.log_every), checkpoint_every=int(g.checkpoint_every),
                         eval_every=int(g.eval_every) if eval_scenes else 0, end=end, fetch_every_step=True)
  logs = loop.LogSettings(workdir, tensorboard=g.tensorboard, progress=g.progress, desc=desc)
  res = loop.run(hooks, state, it, cadence, ckpt, logs, stop)
  return GailResult(state=res.state, iteration=res.step, stopped_by=res.stopped_by, last_metrics=res.last_metrics,
                    checkpoint_dir=ckpt.directory)
