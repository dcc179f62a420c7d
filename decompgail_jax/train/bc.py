"""BC pretraining: label-smoothed next-token cross-entropy, the sharded train / eval steps and BC's
hooks into the shared training loop (`train.loop`).

`train_and_evaluate(config, workdir)` resumes from the newest checkpoint in `workdir` and continues
bit-identically to an uninterrupted run: the state holds params, optimizer state (with the
gradient accumulator), step and loop key; per-step dropout keys are `fold_in(key, step)`; the data
iterator restarts at the saved micro step. All intervals (num_steps, log/eval/checkpoint_every,
checkpoint numbers) count optimizer updates; one update = `grad_accum_steps` micro steps.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
import sys
from typing import Any, Callable, ClassVar, Iterator

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from decompgail_jax import pretrained
from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing, loop, mesh as mesh_lib, metrics_log, optim, state as state_lib
from decompgail_jax.train import resume_guard, workdir_lock
from decompgail_jax.train.task import BCTask, DataSpec, TokenPredictions, make_task
from decompgail_jax.xla_options import compiler_options

_log = logging.getLogger(__name__)


def default_train_config() -> ml_collections.ConfigDict:
  """The `config.train` section for BC (smart_catk.md 7.1 defaults; sizes for the synthetic world).

  Derived, not stored: per-device batch = global_batch / (grad_accum_steps x devices).
  """
  return ml_collections.ConfigDict(dict(
      task="smart",             # see train.task.TASKS
      train_cache="",           # bin/preprocess cache folder of the training split (task "smart")
      eval_cache="",            # ... of the validation split ('' disables validation)
      eval_max_batches=0,       # validation batches per evaluation (0: the whole split)
      train_max_agents=32,      # CAT-K train_max_num: agents in the loss per training scene
      seed=817,
      global_batch=8,           # scenes per optimizer update, over all devices and micro steps
      num_steps=optim.OptimConfig.num_updates,  # optimizer updates
      # the optimizer's fields (optim.OptimConfig: AdamW, cosine schedule, clipping, accumulation)
      **{k: v for k, v in dataclasses.asdict(optim.OptimConfig()).items() if k != "num_updates"},
      label_smoothing=0.1,
      topk=5,                   # topk_accuracy: target among the k highest logits
      log_every=50,
      eval_every=500,           # 0 disables validation
      checkpoint_every=500,
      keep=3,                   # most recent checkpoints kept
      keep_best=1,              # plus the best by best_metric (0: none)
      best_metric="val_loss",
      best_mode="min",
      async_checkpoint=True,
      progress=True,
      tensorboard=True,
      fast_compile=False,       # XLA backend optimisation level 0: about half the CPU compile time, slower steps
      dropout_prng="rbg",       # dropout masks' PRNG: rbg (XLA's bit generator) or threefry (smart_task.dropout_key)
      token_noise_k=1,          # SMART's noisy tokenization: sample among the k nearest tokens (1: off)
      token_noise_temperature=0.2,  # ... with logits -box distance (m) / temperature
      closed_loop_k=0,          # CAT-K closed-loop SFT: train on the policy's own rollout, each decision the
                                # top-k token nearest the log (0: off; CAT-K 32); targets lead back to the log
      init_checkpoint="",       # warm start: params of this workdir or shipped name (fresh optimizer and schedule)
      init_step=-1,             # ... at this step (-1: the latest)
  ))


# ----------------------------------------------------------------------------------------------
# Loss and metrics (pure).


def token_stats(pred: TokenPredictions, label_smoothing: float, topk: int) -> dict[str, jax.Array]:
  """Sums over the masked entries: loss_sum, correct, topk_correct, count (all f32 [])."""
  logits = pred.logits.astype(jnp.float32)
  num_classes = logits.shape[-1]
  targets = jnp.clip(pred.targets, 0, num_classes - 1)
  labels = optax.smooth_labels(jax.nn.one_hot(targets, num_classes), label_smoothing)
  ce = optax.softmax_cross_entropy(logits, labels)
  mask = pred.mask.astype(jnp.float32)
  target_logit = jnp.take_along_axis(logits, targets[..., None], axis=-1)
  rank = jnp.sum(logits > target_logit, axis=-1)  # how many classes score strictly higher
  return {
      "loss_sum": jnp.sum(ce * mask),
      "correct": jnp.sum((rank == 0) * mask),
      "topk_correct": jnp.sum((rank < topk) * mask),
      "count": jnp.sum(mask),
  }


def stats_to_metrics(stats: dict[str, Any]) -> dict[str, Any]:
  """Means over the masked entries (0 when there are none)."""
  n = jnp.maximum(stats["count"], 1.0)
  return {"loss": stats["loss_sum"] / n, "accuracy": stats["correct"] / n,
          "topk_accuracy": stats["topk_correct"] / n, "num_tokens": stats["count"]}


def bc_loss(params: Any, batch: Any, key: jax.Array | None, *, predict: Callable, label_smoothing: float,
            topk: int) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Mean label-smoothed CE over the valid (agent, step) entries of the whole (global) batch."""
  stats = token_stats(predict(params, batch, key), label_smoothing, topk)
  return stats["loss_sum"] / jnp.maximum(stats["count"], 1.0), stats


# ----------------------------------------------------------------------------------------------
# Steps (pure; jitted by `make_steps`).


def train_step(state: state_lib.TrainState, batch: Any, *, predict: Callable, tx: optax.GradientTransformation,
               label_smoothing: float, topk: int) -> tuple[state_lib.TrainState, dict[str, jax.Array]]:
  """One micro step: forward, backward, optimizer (MultiSteps applies the update every k calls)."""
  key = jax.random.fold_in(state.key, state.step)
  loss_fn = functools.partial(bc_loss, predict=predict, label_smoothing=label_smoothing, topk=topk)
  (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = stats_to_metrics(stats)
  metrics["loss"] = loss
  metrics["grad_norm"] = optax.tree.norm(grads)
  new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
  return new_state, metrics


def eval_step(params: Any, batch: Any, *, predict: Callable, label_smoothing: float, topk: int) -> dict:
  """Sums (see `token_stats`) of one validation batch, deterministic (no dropout)."""
  return token_stats(predict(params, batch, None), label_smoothing, topk)


@dataclasses.dataclass(frozen=True)
class Steps:
  """The jitted steps for one mesh: `train(state, batch)` (donates state) and `eval(params, batch)`."""
  train: Callable
  eval: Callable


def make_steps(task: BCTask, tx: optax.GradientTransformation, cfg: ml_collections.ConfigDict,
               mesh: jax.sharding.Mesh, abstract_state: Any) -> Steps:
  """jit over the mesh: batch sharded on 'data', state replicated; the same code on 1 or N devices."""
  shardings = jax.tree.map(lambda a: a.sharding, abstract_state)
  rep, data = mesh_lib.replicated(mesh), mesh_lib.batch_sharded(mesh)
  kw = dict(predict=task.predict, label_smoothing=float(cfg.label_smoothing), topk=int(cfg.topk))
  opts = compiler_options(cfg.get("fast_compile", False))
  train = jax.jit(functools.partial(train_step, tx=tx, **kw), in_shardings=(shardings, data),
                  out_shardings=(shardings, rep), donate_argnums=0, compiler_options=opts)
  evaluate = jax.jit(functools.partial(eval_step, **kw), in_shardings=(shardings.params, data), out_shardings=rep,
                     compiler_options=opts)
  return Steps(train=train, eval=evaluate)


def evaluate(steps: Steps, params: Any, batches, mesh) -> dict[str, float]:
  """val_loss, val_accuracy, val_topk_accuracy over all validation batches (token-weighted)."""
  total = None
  for b in batches:
    s = steps.eval(params, mesh_lib.shard_batch(b, mesh))
    total = s if total is None else jax.tree.map(jnp.add, total, s)
  if total is None:
    return {}
  m = jax.device_get(stats_to_metrics(total))
  return {f"val_{k}": float(v) for k, v in m.items()}


# ----------------------------------------------------------------------------------------------
# The loop: `train.loop.run` with BC's hooks.


# The loop's stop flag and divergence error live in `train.loop`; these names are the ones the CLI
# and tests have always imported.
TrainingDivergedError = loop.TrainingDivergedError
StopSignals = loop.StopSignals


@dataclasses.dataclass(frozen=True)
class TrainResult:
  """What a run ended with. `stopped_by`: None (finished) or the signal number that stopped it."""
  state: Any
  update: int
  stopped_by: int | None
  last_metrics: dict
  best_step: int | None
  checkpoint_dir: str


def _window_means(window: list[dict]) -> dict[str, float]:
  w = np.asarray([m["num_tokens"] for m in window], np.float64)
  wsum = max(float(w.sum()), 1.0)
  out = {k: float(np.sum([m[k] * wi for m, wi in zip(window, w)]) / wsum) for k in ("loss", "accuracy", "topk_accuracy")}
  out["grad_norm"] = float(np.mean([m["grad_norm"] for m in window]))
  out["num_tokens"] = float(np.mean(w))
  return out


@dataclasses.dataclass(frozen=True)
class _BCHooks:
  """BC's part of `loop.run`: one update = `accum` micro steps (records: one per micro step, left
  on device until the loop's next fetch); log lines are token-weighted means over the window."""
  finite_keys: ClassVar[tuple[str, ...]] = ("loss", "grad_norm")
  steps: Steps
  task: BCTask
  batches: Iterator
  mesh: jax.sharding.Mesh
  accum: int
  schedule: Callable[[int], Any]
  wording: loop.Wording

  def step(self, state: state_lib.TrainState, step: int, timer: metrics_log.SectionTimer
           ) -> tuple[state_lib.TrainState, list[dict]]:
    records = []
    for _ in range(self.accum):
      with timer.section("data"):
        batch = mesh_lib.shard_batch(next(self.batches), self.mesh)
      with timer.section("step"):
        state, m = self.steps.train(state, batch)
      records.append(m)
    return state, records

  def evaluate(self, state: state_lib.TrainState, step: int) -> dict[str, float]:
    return evaluate(self.steps, state.params, self.task.eval_batches(), self.mesh)

  def summarize(self, records: list[dict], step: int, sections: dict[str, float], elapsed: float) -> dict:
    n_updates = len(records) / self.accum
    line = _window_means(records)
    line["lr"] = float(self.schedule(step - 1))
    busy = elapsed - sections.get("eval", 0.0)
    line["steps_per_sec"] = n_updates / max(busy, 1e-9)
    for name in ("data", "step", "checkpoint"):
      line[f"{'data_wait' if name == 'data' else name}_s"] = sections.get(name, 0.0) / n_updates
    return line


def _wording(accum: int) -> loop.Wording:
  return loop.Wording(name="bc", unit="update",
                      diverged_at=lambda update, i: f"update {update} (micro step {(update - 1) * accum + i})",
                      diverged_hint="lower train.learning_rate or train.clip_norm, or check the data")


def _warm_start(cfg: ml_collections.ConfigDict, task: BCTask, tx: optax.GradientTransformation, key: jax.Array,
                abstract: state_lib.TrainState) -> state_lib.TrainState:
  """A fresh state (step 0, new optimizer, same loop key as a cold start) around the params of
  `train.init_checkpoint`; the vocabulary must match and the params tree must be this model's."""
  init = pretrained.resolve(str(cfg.init_checkpoint))
  step = int(cfg.get("init_step", -1))
  step = "latest" if step < 0 else step
  params = checkpointing.restore_params(init, step, vocab_hash=task.vocab_hash)
  want = jax.tree.map(lambda a: (tuple(a.shape), jnp.dtype(a.dtype)), abstract.params)
  got = jax.tree.map(lambda a: (tuple(a.shape), jnp.dtype(a.dtype)), params)
  if jax.tree.structure(want) != jax.tree.structure(got) or jax.tree.leaves(want) != jax.tree.leaves(got):
    raise UserError(f"config: train.init_checkpoint={cfg.init_checkpoint!r}: its params are not this model's "
                    f"(another preset or vocabulary size?)")
  _, loop_key = jax.random.split(key)
  params = jax.tree.map(lambda x, a: jax.device_put(np.asarray(x), a.sharding), params, abstract.params)
  return jax.jit(lambda p, k: state_lib.state_from_params(p, tx, k),
                 out_shardings=jax.tree.map(lambda a: a.sharding, abstract))(params, loop_key)


def check_train_config(cfg: ml_collections.ConfigDict) -> None:
  """Impossible `train.*` values are a one-line config error naming the field, before any work."""
  for name, low in (("num_steps", 1), ("global_batch", 1), ("grad_accum_steps", 1), ("log_every", 1),
                    ("checkpoint_every", 1), ("keep", 1), ("eval_every", 0), ("keep_best", 0)):
    if name in cfg and int(cfg[name]) < low:
      raise UserError(f"config: train.{name}={cfg[name]}: must be >= {low}")
  lr = float(cfg.get("learning_rate", 1.0))
  if not (lr > 0 and math.isfinite(lr)):  # NaN fails `> 0` too
    raise UserError(f"config: train.learning_rate={cfg.learning_rate}: must be a finite number > 0")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, task: BCTask | None = None,
                       mesh: jax.sharding.Mesh | None = None, stop: StopSignals | None = None,
                       allow_config_change: bool = False) -> TrainResult:
  """Trains (or resumes) BC in `workdir`: checkpoints, metrics.jsonl, tb/ and a progress bar.

  A resume under other training settings than the checkpoint's is a one-line error unless
  `allow_config_change` (`resume_guard`). One run per workdir (`workdir_lock`: a second one is a
  one-line error); the first JAX process holds the lock for all of them."""
  check_train_config(config.train)
  with workdir_lock.locked(workdir, enabled=jax.process_index() == 0):
    return _train_and_evaluate(config, workdir, task, mesh, stop, allow_config_change)


def _train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, task: BCTask | None,
                        mesh: jax.sharding.Mesh | None, stop: StopSignals | None,
                        allow_config_change: bool = False) -> TrainResult:
  cfg = config.train
  mesh = mesh_lib.make_mesh() if mesh is None else mesh
  accum = int(cfg.grad_accum_steps)
  per_dev = mesh_lib.per_device_batch(int(cfg.global_batch), accum, mesh.size)
  local_devices = sum(1 for d in mesh.devices.flat if d.process_index == jax.process_index())
  spec = DataSpec(host_batch=per_dev * local_devices, process_index=jax.process_index(),
                  process_count=jax.process_count())
  task = make_task(config, spec) if task is None else task
  num_updates = int(cfg.num_steps)
  tx = optim.policy_optimizer(cfg, num_updates=num_updates)
  schedule = optim.make_schedule(optim.OptimConfig.from_config(cfg, num_updates))
  key = jax.random.key(int(cfg.seed))
  abstract = state_lib.abstract_train_state(task.init_params, tx, key, mesh)
  ckpt = checkpointing.Checkpointer(workdir, config=config, vocab_hash=task.vocab_hash, keep=cfg.keep,
                                    keep_best=cfg.keep_best, best_metric=cfg.best_metric,
                                    best_mode=cfg.best_mode, async_save=cfg.async_checkpoint)
  latest = ckpt.latest_step()
  if latest is not None:
    changes = resume_guard.check_resume(ckpt.read_config(latest), config, resume_guard.BC_FREE,
                                        allow=allow_config_change, where=workdir)
    state = ckpt.restore(latest, abstract, vocab_hash=task.vocab_hash)
    if changes and jax.process_index() == 0:
      print(f"train_bc: resumed with changed settings: {'; '.join(changes)}", file=sys.stderr)
    _log.info("resumed from %s/%d", ckpt.directory, latest)
  elif cfg.get("init_checkpoint"):
    state = _warm_start(cfg, task, tx, key, abstract)
    _log.info("initialised from %s (step %s)", cfg.init_checkpoint, cfg.get("init_step", -1))
  else:
    state = state_lib.create_train_state(task.init_params, tx, key, mesh, host_init=task.host_init)
  micro = int(jax.device_get(state.step))
  if micro % accum:
    raise UserError(f"{ckpt.directory}: checkpoint at micro step {micro} is not a multiple of "
                    f"train.grad_accum_steps={accum} (was it written with another accumulation?)")
  update = micro // accum
  steps = make_steps(task, tx, cfg, mesh, abstract)
  hooks = _BCHooks(steps=steps, task=task, batches=task.train_batches(micro), mesh=mesh, accum=accum,
                   schedule=schedule, wording=_wording(accum))
  eval_every = int(cfg.eval_every) if task.eval_batches is not None else 0
  cadence = loop.Cadence(num_steps=num_updates, log_every=int(cfg.log_every),
                         checkpoint_every=int(cfg.checkpoint_every), eval_every=eval_every)
  logs = loop.LogSettings(workdir, tensorboard=cfg.tensorboard, progress=cfg.progress, desc="bc")
  try:
    res = loop.run(hooks, state, update, cadence, ckpt, logs, stop)
    best = ckpt.best_step()
  finally:
    ckpt.close()
  return TrainResult(state=res.state, update=res.step, stopped_by=res.stopped_by, last_metrics=res.last_metrics,
                     best_step=best, checkpoint_dir=ckpt.directory)
