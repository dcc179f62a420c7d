"""Default settings of the motion-token vocabulary and the tokenizer (`tokens_config()`)."""
from __future__ import annotations

import ml_collections

# Agent types in vocabulary order (Scene.agent_type): 0 vehicle, 1 pedestrian, 2 cyclist.
TYPE_NAMES = ("veh", "ped", "cyc")


def tokens_config() -> ml_collections.ConfigDict:
  """The reference (CAT-K `agent_vocab_555_s2`) settings, smart_catk.md 5.

  Fields:
    vocab_size: tokens per agent type (all types share one output head of this size).
    shift: 10 Hz steps per token (0.5 s); num_token_steps: tokens per 91-step log (18).
    tolerance: k-disks radius (mean box-corner distance, metres) per type.
    box_length / box_width: canonical box per type (metres), never the real agent size.
    heading_threshold: heading jumps over this (rad) between valid steps are copied forward.
    seed: clustering seed; max_segments: snippets collected per type (2048 x 100).
    min_valid_steps: agents with fewer valid steps are skipped when collecting snippets.
    dedup_resolution: snippets equal after rounding to this grid (m / rad) count once.
    vocab_path: the vocabulary `.npz` the model and the tokenizer use ('' = none chosen yet).
  """
  c = ml_collections.ConfigDict()
  c.vocab_size = 2048
  c.shift = 5
  c.num_token_steps = 18
  c.tolerance = ml_collections.ConfigDict({"veh": 0.05, "ped": 0.05, "cyc": 0.05})
  c.box_length = ml_collections.ConfigDict({"veh": 4.8, "ped": 1.0, "cyc": 2.0})
  c.box_width = ml_collections.ConfigDict({"veh": 2.0, "ped": 1.0, "cyc": 1.0})
  c.heading_threshold = 1.5
  c.seed = 2
  c.max_segments = 204800
  c.min_valid_steps = 30
  c.dedup_resolution = 0.002
  c.vocab_path = ""
  return c


def box_sizes(cfg: ml_collections.ConfigDict) -> tuple[tuple[float, float], ...]:
  """((length, width) per type in TYPE_NAMES order)."""
  return tuple((float(cfg.box_length[n]), float(cfg.box_width[n])) for n in TYPE_NAMES)


def tolerances(cfg: ml_collections.ConfigDict) -> tuple[float, ...]:
  return tuple(float(cfg.tolerance[n]) for n in TYPE_NAMES)


def synthetic_tokens_config() -> ml_collections.ConfigDict:
  """The tokens of the synthetic world: the committed vocabulary `decompgail_jax/assets/vocab_synthetic.npz`.

  Built from the 400-scene synthetic training split with
    bin/build_vocab --cache data/cache/training --output decompgail_jax/assets/vocab_synthetic.npz \\
      tokens.tolerance.ped=0.02 tokens.tolerance.cyc=0.03
  (synthetic pedestrians and cyclists move too smoothly to fill 2048 disks at 0.05 m).
  """
  import importlib.resources
  c = tokens_config()
  c.tolerance.ped = 0.02
  c.tolerance.cyc = 0.03
  c.vocab_path = str(importlib.resources.files("decompgail_jax") / "assets" / "vocab_synthetic.npz")
  return c
