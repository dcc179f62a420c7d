"""The frozen, hashable `RolloutConfig` that `rollout` takes, and its ConfigDict section (`rollout_config()`).

`rollout` is jitted with its config static, so the ConfigDict is turned into a frozen dataclass
first (`RolloutConfig.from_config`).
"""
from __future__ import annotations

import dataclasses

import ml_collections

from decompgail_jax.configlib import dataclass_from

DISTRIBUTIONS = ("top_k", "full", "closest_top_k")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """Static rollout settings (the WOSAC submission's at the defaults).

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
    return dataclass_from(cls, cfg, name="rollout", **overrides)


def rollout_config() -> ml_collections.ConfigDict:
  """The WOSAC-submission settings (smart_catk.md 8: top-48, temperature 1, 32 rollouts): the fields
  of `RolloutConfig` at their defaults."""
  return ml_collections.ConfigDict(dataclasses.asdict(RolloutConfig()))
