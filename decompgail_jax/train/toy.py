"""A toy BC task (a small Linen MLP over random features) to test the training machinery fast.

Batches are a deterministic function of (seed, micro step, process), as the real loader's are.
"""
from __future__ import annotations

import hashlib
from typing import Any, Iterator

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from decompgail_jax.train.task import BCTask, DataSpec, TokenPredictions


@flax.struct.dataclass
class ToyBatch:
  """x: f32 [B, N, D] features; target: i32 [B, N] tokens; mask: bool [B, N] valid entries."""
  x: Any
  target: Any
  mask: Any


class ToyModel(nn.Module):
  """Per-entry MLP with dropout: [B, N, D] -> logits [B, N, V]."""
  hidden: int
  vocab: int
  dropout: float = 0.1

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    h = nn.gelu(nn.Dense(self.hidden)(x))
    h = nn.Dropout(self.dropout, deterministic=not train)(h)
    return nn.Dense(self.vocab)(h)


def toy_config() -> ml_collections.ConfigDict:
  """The `config.toy` section."""
  return ml_collections.ConfigDict(dict(num_items=6, dim=8, vocab=16, hidden=32, dropout=0.1,
                                        num_eval_batches=2, nan_at_step=-1))


def make_batch(cfg: ml_collections.ConfigDict, seed: int, step: int, process: int, batch: int,
               split: int = 0) -> ToyBatch:
  """Batch number `step` of `split` (0 train, 1 eval). Targets follow a fixed linear rule."""
  rng = np.random.default_rng([seed, split, step, process])
  x = rng.normal(size=(batch, cfg.num_items, cfg.dim)).astype(np.float32)
  w = np.random.default_rng(seed).normal(size=(cfg.dim, cfg.vocab))
  target = np.argmax(x @ w, axis=-1).astype(np.int32)
  mask = rng.uniform(size=(batch, cfg.num_items)) < 0.8
  if split == 0 and step == cfg.nan_at_step:
    x[:] = np.nan
  return ToyBatch(x=x, target=target, mask=mask)


def make_task(config: ml_collections.ConfigDict, spec: DataSpec) -> BCTask:
  cfg = config.toy
  model = ToyModel(hidden=cfg.hidden, vocab=cfg.vocab, dropout=cfg.dropout)
  seed = int(config.train.seed)

  def init_params(key: jax.Array) -> Any:
    return model.init(key, jnp.zeros((1, cfg.num_items, cfg.dim), jnp.float32), train=False)["params"]

  def predict(params: Any, batch: ToyBatch, key: jax.Array | None) -> TokenPredictions:
    train = key is not None
    logits = model.apply({"params": params}, batch.x, train=train, rngs={"dropout": key} if train else {})
    return TokenPredictions(logits=logits, targets=batch.target, mask=batch.mask)

  def train_batches(start: int) -> Iterator[ToyBatch]:
    step = start
    while True:
      yield make_batch(cfg, seed, step, spec.process_index, spec.host_batch)
      step += 1

  def eval_batches():
    return [make_batch(cfg, seed, i, spec.process_index, spec.host_batch, split=1) for i in range(cfg.num_eval_batches)]

  vocab_hash = hashlib.sha256(f"toy-{cfg.vocab}".encode()).hexdigest()[:16]
  return BCTask(init_params=init_params, predict=predict, train_batches=train_batches,
                eval_batches=eval_batches, vocab_hash=vocab_hash, extras={"model": model})


def toy_bc_config() -> ml_collections.ConfigDict:
  """A complete BC config over the toy task (tests and smoke runs)."""
  from decompgail_jax.train.bc import default_train_config  # local: bc imports task, not toy
  train = default_train_config()
  train.update(dict(task="toy", global_batch=8, num_steps=8, log_every=2, eval_every=4, checkpoint_every=2,
                    progress=False, tensorboard=True, async_checkpoint=True))
  return ml_collections.ConfigDict(dict(train=train, toy=toy_config()))
