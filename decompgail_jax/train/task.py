"""The small interface between the trainers and a model + its data: `BCTask`.

A task bundles pure functions (no jit inside): params init, a teacher-forced forward that returns
`TokenPredictions`, and host-local batch iterators whose position is derived from the step, so a
resumed run sees exactly the batches an uninterrupted one would. Tasks are built by factories
`make_task(config, spec: DataSpec) -> BCTask` named by `config.train.task`.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Iterable, Iterator

import flax.struct
import jax
import ml_collections

from decompgail_jax.errors import UserError

# config.train.task -> module with `make_task(config, spec)`.
TASKS = {
    "smart": "decompgail_jax.train.smart_task",
    "toy": "decompgail_jax.train.toy",
}


@flax.struct.dataclass
class TokenPredictions:
  """Next-token predictions of a teacher-forced forward pass over `...` = (scenes, agents, steps).

  logits: f32 [..., V]   unnormalised scores over the motion-token vocabulary.
  targets: i32 [...]     the BC target token per entry.
  mask: bool [...]       entries that count (valid input pose, valid target, trained agent).
  """
  logits: jax.Array
  targets: jax.Array
  mask: jax.Array


@dataclasses.dataclass(frozen=True)
class DataSpec:
  """How this process takes part: `host_batch` scenes per micro step, its index among `count`."""
  host_batch: int
  process_index: int = 0
  process_count: int = 1


@dataclasses.dataclass(frozen=True)
class BCTask:
  """A model plus its data, as BC (and later GAIL) training sees them.

  init_params(key) -> params            pure; the same key gives the same params on every host.
  predict(params, batch, key) -> TokenPredictions
                                        pure teacher-forced forward; `key` is the dropout key in
                                        training and None for deterministic evaluation.
  train_batches(start) -> iterator      host-local batches (numpy pytrees, leading axis
                                        `spec.host_batch`) for micro steps start, start+1, ...
  eval_batches() -> iterable or None    host-local validation batches, the same every call.
  vocab_hash: str                       hash of the motion vocabulary, stored in checkpoints.
  extras: dict                          anything model-specific (e.g. the Linen module).
  host_init(shapes, seed) -> params     or None: params of init_params' shapes drawn with numpy
                                        (state.create_train_state): no jitted random init to compile.
  """
  init_params: Callable[[jax.Array], Any]
  predict: Callable[[Any, Any, jax.Array | None], TokenPredictions]
  train_batches: Callable[[int], Iterator[Any]]
  eval_batches: Callable[[], Iterable[Any]] | None = None
  vocab_hash: str = ""
  extras: dict = dataclasses.field(default_factory=dict)
  host_init: Callable[[Any, Any], Any] | None = None


def make_task(config: ml_collections.ConfigDict, spec: DataSpec) -> BCTask:
  """Builds the task named by `config.train.task`."""
  name = config.train.task
  if name not in TASKS:
    raise UserError(f"config: train.task={name!r} is not one of {sorted(TASKS)}")
  module = importlib.import_module(TASKS[name])
  return module.make_task(config, spec)
