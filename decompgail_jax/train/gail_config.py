"""GAIL fine-tuning settings: the ConfigDict builder behind configs/decompgail.py and configs/ps_gail.py,
and the frozen, hashable `GailLossConfig` the jitted iteration takes as a static.

`gail_config(arg, kind)` parses `arg` = comma-separated tokens: known variant names (below) are
applied in order, anything else is the cache root (holding `training/` and `validation/`
bin/preprocess caches; default "cache"). Variants:
  womd              the paper's real-WOMD settings (Table 3): SMART-tiny, batch 80, 1 fresh rollout per
                    scene and step, 2 epochs, 32 eval rollouts on 880 validation scenes (the 2 % split);
                    the config files also swap in configs/data_womd.py's data section.
  no_scene, no_interaction, mean_interaction, no_social, mean_social   Table 2's ablations.
  wgan_gp, r1, r2   a gradient penalty (weight 1) on the discriminator (appendix B).
  unfreeze_map      the map encoder is trained too (appendix D).
  k5, k10, all      PS-GAIL neighbour count (5, 10, or every agent within 60 m).
  tiny              test sizes (a few agents and map tokens, a 1-layer model); used by the tests.
"""
from __future__ import annotations

import dataclasses

import ml_collections

from decompgail_jax.data.config import default_data_config
from decompgail_jax.models.presets import model_config
from decompgail_jax.sim.config import rollout_config
from decompgail_jax.tokens.config import synthetic_tokens_config

VARIANTS = ("womd", "no_scene", "no_interaction", "mean_interaction", "no_social", "mean_social", "wgan_gp", "r1",
            "r2", "unfreeze_map", "k5", "k10", "all", "tiny")
PENALTIES = ("none", "wgan_gp", "r1", "r2")


def optim_section(lr: float) -> ml_collections.ConfigDict:
  """An `optim.OptimConfig` section: Adam(W) with weight decay 0.01 at a constant rate (paper A)."""
  return ml_collections.ConfigDict(dict(learning_rate=lr, schedule="constant", min_lr_ratio=1.0, warmup_steps=0,
                                        weight_decay=0.01, b1=0.9, b2=0.999, eps=1e-8, clip_norm=0.5,
                                        grad_accum_steps=1))


def disc_section(hidden: int, heads: int, head_dim: int, kind: str) -> ml_collections.ConfigDict:
  """Fields of `models.discriminator.DiscConfig`."""
  return ml_collections.ConfigDict(dict(
      kind=kind, hidden_dim=hidden, num_heads=heads, head_dim=head_dim, num_freq_bands=64, mlp_embed_width=128,
      mlp_width=128, num_temporal_layers=2, num_map_layers=2, num_blocks=2, time_window=6, pl2a_radius=30.0,
      k_map_agent=64, a2a_radius=60.0, k_neighbours=0, runtime_k=False, num_agent_types=3,
      rel_table_points=1024, temporal_max_dist=150.0))


def gail_section() -> ml_collections.ConfigDict:
  """`config.gail`: the loop, the losses (paper Table 3) and the ablation switches."""
  return ml_collections.ConfigDict(dict(
      train_cache="", eval_cache="", seed=1234, init_step="best",
      global_batch=8,                 # scenes per iteration over all devices (the paper: 80)
      num_iterations=200, log_every=1, eval_every=50, eval_num_scenes=16, eval_batch=8, eval_seed=7,
      eval_threads=1,                 # eval rollout batches at once (threads; sim.batches)
      checkpoint_every=50, keep=2, progress=True, tensorboard=True,
      fast_compile=False,             # XLA opt level 0 for the iteration (CPU smoke runs: faster compile)
      # reward / discriminator decomposition (Table 2 ablations)
      scene_realism=True, interaction_realism=True,
      interaction_weighting="decay",  # decay: w_ij = w_alpha exp(-d/w_beta); mean: 1/|N_i|
      social_weighting="decay",       # decay: lambda_ij = lambda_alpha exp(-d/lambda_beta); mean; none
      w_alpha=10.0, w_beta=2.5, lambda_alpha=1.0, lambda_beta=2.5,
      social_k=0, social_radius=60.0,  # neighbour set of the social reward (k <= 0: every agent in range)
      gradient_penalty="none", gp_weight=1.0,
      # social PPO
      gamma=0.99, gae_lambda=0.95, clip=0.2, value_weight=1e-3, bc_weight=1.0, entropy_weight=0.0,
      normalize_advantages=True, label_smoothing=0.1,
      unfreeze_map=False,
      policy_optim=optim_section(5e-5), disc_optim=optim_section(1e-4),
  ))


def _apply_variant(c: ml_collections.ConfigDict, v: str) -> None:
  g = c.gail
  if v == "no_scene":
    g.scene_realism = False
  elif v == "no_interaction":
    g.interaction_realism = False
  elif v == "mean_interaction":
    g.interaction_weighting = "mean"
  elif v == "no_social":
    g.social_weighting = "none"
  elif v == "mean_social":
    g.social_weighting = "mean"
  elif v in ("wgan_gp", "r1", "r2"):
    g.gradient_penalty = v
  elif v == "unfreeze_map":
    g.unfreeze_map = True
  elif v in ("k5", "k10", "all"):
    c.disc.k_neighbours = {"k5": 5, "k10": 10, "all": 0}[v]
  elif v == "womd":
    c.model = model_config("tiny")
    c.model.vocab_size = c.tokens.vocab_size
    c.model.dropout = 0.0
    c.disc.update(disc_section(128, 8, 16, c.disc.kind))
    c.gail.update(dict(global_batch=80, num_iterations=2 * (487_002 // 80),  # 2 epochs eval_every=500, eval_num_scenes=880, eval_batch=80,
                       checkpoint_every=500))
    c.rollout.num_rollouts = 1
    c.eval_rollout.num_rollouts = 32
  elif v == "tiny":
    c.data.update(dict(max_agents=8, max_map_tokens=32, max_edge_points=16, max_lane_points=16, max_signal_lanes=2))
    c.tokens.vocab_size = 32
    c.tokens.vocab_path = ""  # a small kinematic vocabulary built at start-up
    c.model.update(dict(vocab_size=32, num_agent_layers=1, num_map_layers=1, num_freq_bands=8, hidden_dim=32,
                        head_dim=8, k_map_map=8, k_map_agent=8, k_agent_agent=4))
    c.disc.update(dict(hidden_dim=32, num_heads=4, head_dim=8, num_freq_bands=8, mlp_embed_width=32, mlp_width=32,
                       num_temporal_layers=1, num_map_layers=1, num_blocks=1, time_window=4, k_map_agent=8,
                       pl2a_radius=20.0))
    c.gail.update(dict(global_batch=8, num_iterations=2, eval_every=2, eval_num_scenes=2, eval_batch=8,
                       checkpoint_every=1, progress=False, tensorboard=False, fast_compile=True))
    c.rollout.num_rollouts = 2
    c.eval_rollout.num_rollouts = 2
    c.eval_rollout.top_k = 8
    c.data.loader.update(dict(read_threads=1, device_prefetch=0))
  else:
    raise ValueError(f"unknown GAIL config variant {v!r} (choose from {VARIANTS})")


def gail_config(arg: str | None, kind: str = "decomposed") -> ml_collections.ConfigDict:
  """The full config: data / tokens / model (as the BC configs, so the BC checkpoint restores),
  disc, rollout (training rollouts: full softmax at temperature 1, so PPO's log-probs are the
  sampling distribution's), eval_rollout (the WOSAC sampler: top-48) and gail."""
  import os

  tokens = [t for t in (arg or "").split(",") if t]
  root = "cache"
  c = ml_collections.ConfigDict()
  c.data = default_data_config()
  c.tokens = synthetic_tokens_config()  # as configs/bc_nano.py, so its checkpoint restores
  c.model = model_config("nano")
  c.model.vocab_size = c.tokens.vocab_size
  c.model.dropout = 0.0
  c.disc = disc_section(64, 4, 8, kind)
  c.disc.update(dict(time_window=4, pl2a_radius=20.0, k_map_agent=32, num_freq_bands=16, mlp_width=64))
  c.rollout = rollout_config()
  c.rollout.update(dict(num_rollouts=2, distribution="full", temperature=1.0))
  c.eval_rollout = rollout_config()
  c.eval_rollout.num_rollouts = 8
  c.gail = gail_section()
  for t in tokens:
    if t in VARIANTS:
      _apply_variant(c, t)
    else:
      root = t
  c.gail.train_cache = os.path.join(root, "training")
  c.gail.eval_cache = os.path.join(root, "validation")
  return c


@dataclasses.dataclass(frozen=True)
class GailLossConfig:
  """The static part of `config.gail` that the jitted iteration reads (see `gail_section`)."""
  scene_realism: bool = True
  interaction_realism: bool = True
  interaction_weighting: str = "decay"
  social_weighting: str = "decay"
  w_alpha: float = 10.0
  w_beta: float = 2.5
  lambda_alpha: float = 1.0
  lambda_beta: float = 2.5
  social_k: int = 0
  social_radius: float = 60.0
  gradient_penalty: str = "none"
  gp_weight: float = 1.0
  gamma: float = 0.99
  gae_lambda: float = 0.95
  clip: float = 0.2
  value_weight: float = 1e-3
  bc_weight: float = 1.0
  entropy_weight: float = 0.0
  normalize_advantages: bool = True
  label_smoothing: float = 0.1
  unfreeze_map: bool = False

  def __post_init__(self):
    if self.interaction_weighting not in ("decay", "mean"):
      raise ValueError(f"gail.interaction_weighting={self.interaction_weighting!r} is not 'decay' or 'mean'")
    if self.social_weighting not in ("decay", "mean", "none"):
      raise ValueError(f"gail.social_weighting={self.social_weighting!r} is not 'decay', 'mean' or 'none'")
    if self.gradient_penalty not in PENALTIES:
      raise ValueError(f"gail.gradient_penalty={self.gradient_penalty!r} is not one of {PENALTIES}")

  @classmethod
  def from_config(cls, g) -> "GailLossConfig":
    return cls(**{f.name: g[f.name] for f in dataclasses.fields(cls)})
