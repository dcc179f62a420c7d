"""Rollout settings (`rollout_config()`) and the frozen, hashable `RolloutConfig` that `rollout` takes.

`rollout` is jitted with its config static, so the ConfigDict is turned into a frozen dataclass
first (`RolloutConfig.from_config`).
"""
from __future__ import annotations

import dataclasses

import ml_collections

DISTRIBUTIONS = ("top_k", "full", "closest_top_k")


def rollout_config() -> ml_collections.ConfigDict:
  """The WOSAC-submission settings (smart_catk.md 8: top-48, temperature 1, 32 rollouts).

  Fields:
    num_rollouts: rollouts per scene (WOSAC wants exactly 32).
    top_k: size of the top-k set when distribution == 'top_k'.
    temperature: logits are divided by this before the softmax (> 0).
    distribution: the policy the rollouts sample from, and under which log-probs are computed:
      'top_k' (the top_k logits, renormalised) or 'full' (the full softmax over the vocabulary);
      'closest_top_k' is CAT-K's closed-loop training rollout, not a policy: among the top_k tokens
      the one whose end box is nearest the log's next box (the most likely where the log has none),
      log-probs under the full softmax (smart_catk.md 7.2).
    teacher_forced: the "log-replay policy": feed the tokenized log instead of samples.
    return_logits: also return the logits of every decision (debug / tests: R x A x 16 x V floats).
    heading_threshold: tokenizer heading cleaning (tokens.heading_threshold).
  """
  c = ml_collections.ConfigDict()
  c.num_rollouts = 32
  c.top_k = 48
  c.temperature = 1.0
  c.distribution = "top_k"
  c.teacher_forced = False
  c.return_logits = False
  c.heading_threshold = 1.5
  return c


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """Static rollout settings; see `rollout_config` for the meaning of each field."""
  num_rollouts: int = 32
  top_k: int = 48
  temperature: float = 1.0
  distribution: str = "top_k"
  teacher_forced: bool = False
  return_logits: bool = False
  heading_threshold: float = 1.5

  def __post_init__(self):
    if self.distribution not in DISTRIBUTIONS:
      raise ValueError(f"rollout.distribution={self.distribution!r} is not one of {DISTRIBUTIONS}")
    if self.num_rollouts < 1:
      raise ValueError(f"rollout.num_rollouts={self.num_rollouts} must be >= 1")
    if self.distribution in ("top_k", "closest_top_k") and self.top_k < 1:
      raise ValueError(f"rollout.top_k={self.top_k} must be >= 1")
    if not self.temperature > 0:
      raise ValueError(f"rollout.temperature={self.temperature} must be > 0")

  @classmethod
  def from_config(cls, cfg=None, **overrides) -> "RolloutConfig":
    """From a ConfigDict / dict with (a subset of) the fields, then keyword overrides."""
    d = {} if cfg is None else dict(cfg.to_dict() if hasattr(cfg, "to_dict") else cfg)
    d.update(overrides)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(d) - names)
    if extra:
      raise ValueError(f"unknown rollout config fields {extra}")
    return cls(**d)
