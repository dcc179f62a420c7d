"""Optimizers: AdamW + cosine schedule + global-norm clipping (+ optional accumulation via MultiSteps).

One factory per trained network: `policy_optimizer` (BC and the GAIL policy update) and
`discriminator_optimizer` (GAIL); both read the same field names from their config section.
"""
from __future__ import annotations

import dataclasses

import ml_collections
import optax

from decompgail_jax.configlib import dataclass_from


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """AdamW settings. `num_updates` counts optimizer updates (not micro steps)."""
  learning_rate: float = 5e-4
  min_lr_ratio: float = 0.01      # cosine decays to learning_rate * min_lr_ratio
  warmup_steps: int = 0
  num_updates: int = 1000
  weight_decay: float = 0.01
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  clip_norm: float = 0.5          # global-norm clipping (CAT-K 0.5); <= 0 disables it
  grad_accum_steps: int = 1       # micro steps per update (optax.MultiSteps)
  schedule: str = "cosine"        # "cosine" or "constant"

  @classmethod
  def from_config(cls, cfg: ml_collections.ConfigDict, num_updates: int | None = None) -> "OptimConfig":
    """Reads the fields present in `cfg` (a train / optimizer config section)."""
    kw = {}
    if "num_updates" not in cfg and "num_steps" in cfg:
      kw["num_updates"] = cfg["num_steps"]
    if num_updates is not None:
      kw["num_updates"] = num_updates
    return dataclass_from(cls, cfg, name="optimizer", shared=True, **kw)


def make_schedule(c: OptimConfig) -> optax.Schedule:
  """Linear warm-up from 0 to `learning_rate`, then cosine to `learning_rate * min_lr_ratio`.

  Indexed by optimizer update. factor(s) = r + (1 - r) (1 + cos(pi min(1, s'/T'))) / 2 after
  warm-up, with s' = s - warmup, T' = num_updates - warmup (smart_catk.md 7.1).
  """
  if c.schedule == "constant":
    return optax.constant_schedule(c.learning_rate)
  if c.schedule != "cosine":
    raise ValueError(f"unknown schedule {c.schedule!r}")
  decay_steps = max(1, c.num_updates - c.warmup_steps)
  cosine = optax.cosine_decay_schedule(c.learning_rate, decay_steps, alpha=c.min_lr_ratio)
  if c.warmup_steps <= 0:
    return cosine
  warm = optax.linear_schedule(0.0, c.learning_rate, c.warmup_steps)
  return optax.join_schedules([warm, cosine], [c.warmup_steps])


def make_optimizer(c: OptimConfig) -> optax.GradientTransformation:
  """clip_by_global_norm -> AdamW(schedule, weight decay), wrapped in MultiSteps when accumulating."""
  parts = []
  if c.clip_norm and c.clip_norm > 0:
    parts.append(optax.clip_by_global_norm(c.clip_norm))
  parts.append(optax.adamw(make_schedule(c), b1=c.b1, b2=c.b2, eps=c.eps, weight_decay=c.weight_decay))
  tx = optax.chain(*parts)
  if c.grad_accum_steps > 1:
    tx = optax.MultiSteps(tx, every_k_schedule=c.grad_accum_steps).gradient_transformation()
  # One flat vector instead of one set of update ops per parameter leaf (hundreds): the same
  # elementwise math (and global norm, up to summation order), far less to trace and compile.
  return optax.flatten(tx)


def policy_optimizer(cfg: ml_collections.ConfigDict, num_updates: int | None = None) -> optax.GradientTransformation:
  """The policy's optimizer (BC: lr 5e-4 cosine, wd 0.01; GAIL: its own section, lr 5e-5)."""
  return make_optimizer(OptimConfig.from_config(cfg, num_updates))


def discriminator_optimizer(cfg: ml_collections.ConfigDict,
                            num_updates: int | None = None) -> optax.GradientTransformation:
  """The discriminator's optimizer (GAIL: lr 1e-4); same fields, its own config section and state."""
  return make_optimizer(OptimConfig.from_config(cfg, num_updates))
