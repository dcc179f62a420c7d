"""GAIL fine-tuning settings: the ConfigDict builder behind configs/decompgail.py and configs/ps_gail.py
(the loss fields' defaults and meaning: `rl.config`'s `DiscLossConfig` and `PolicyLossConfig`).

`gail_config(arg, kind)` parses `arg` = comma-separated tokens: the first is the cache root (holding
`training/` and `validation/` bin/preprocess caches; default "cache") unless it is a variant name,
every later one must be a variant name (anything else is a one-line ValueError). The order of the
variants does not matter: the size presets (`womd`, `tiny`) are applied first, then the others,
each of which sets its own fields only; contradictory pairs (two presets, two neighbour counts,
two penalties, `no_social` + `mean_social`, ...) are a ValueError naming both. Variants:
  womd              the paper's real-WOMD settings (Table 3): SMART-tiny, batch 80, 1 fresh rollout per
                    scene and step, 2 epochs, 32 eval rollouts on 880 validation scenes (the 2 % split)
                    every 500 iterations, configs/data_womd.py's data section.
  tiny              test sizes (a few agents and map tokens, a 1-layer model); used by the tests.
  no_scene, no_interaction, mean_interaction, no_social, mean_social   Table 2's ablations.
  wgan_gp, r1, r2   a gradient penalty (weight 1) on the discriminator (appendix B).
  unfreeze_map      the map encoder is trained too (appendix D).
  k5, k10, all      PS-GAIL neighbour count (5, 10, or every agent within 60 m).
  policy_backbone   PS-GAIL only: the discriminator is the policy's agent decoder (initialised from the
                    BC checkpoint) with a binary head (paper eq. 3; `models.policy_discriminator`).
"""
from __future__ import annotations

import dataclasses

import ml_collections

from decompgail_jax.data.config import default_data_config, womd_data_config
from decompgail_jax.models.discriminator import DiscConfig
from decompgail_jax.models.presets import model_config
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.sim.config import rollout_config
from decompgail_jax.tokens.config import synthetic_tokens_config
from decompgail_jax.train.gail_spec import GailSpec
from decompgail_jax.train.optim import OptimConfig

PRESETS = ("womd", "tiny")  # size presets: applied before every other variant
VARIANTS = PRESETS + ("no_scene", "no_interaction", "mean_interaction", "no_social", "mean_social", "wgan_gp", "r1",
                      "r2", "unfreeze_map", "k5", "k10", "all", "policy_backbone")
# Variants that set the same fields to different values: at most one of each group per config.
EXCLUSIVE = (PRESETS, ("no_social", "mean_social"), ("wgan_gp", "r1", "r2"), ("k5", "k10", "all"))


def optim_section(lr: float) -> ml_collections.ConfigDict:
  """An `optim.OptimConfig` section: Adam(W) with weight decay 0.01 at a constant rate (paper A)."""
  fields = dataclasses.asdict(OptimConfig(learning_rate=lr, schedule="constant", min_lr_ratio=1.0, warmup_steps=0))
  del fields["num_updates"]  # gail.num_iterations
  return ml_collections.ConfigDict(fields)


def disc_section(hidden: int, heads: int, head_dim: int, kind: str) -> ml_collections.ConfigDict:
  """Fields of `models.discriminator.DiscConfig` (backbone "separate": the discriminator's own network)."""
  # k_map_agent: caps bind for < 1 % of targets (bin/dataset_stats): 256 within 30 m on WOMD-shaped scenes.
  return ml_collections.ConfigDict(dataclasses.asdict(DiscConfig(
      kind=kind, backbone="separate", hidden_dim=hidden, num_heads=heads, head_dim=head_dim, k_map_agent=256)))


def gail_section() -> ml_collections.ConfigDict:
  """`config.gail`: the loop, and the losses (paper Table 3) and ablation switches (the fields of
  `DiscLossConfig` and `PolicyLossConfig`, at their defaults)."""
  return ml_collections.ConfigDict(dict(
      train_cache="", eval_cache="", seed=1234, init_step="best",
      global_batch=8,                 # scenes per iteration over all devices (the paper: 80)
      num_iterations=200, log_every=1, eval_every=50, eval_num_scenes=16, eval_batch=8, eval_seed=7,
      eval_threads=1,                 # eval rollout batches at once (threads; sim.driver)
      checkpoint_every=50, keep=2, progress=True, tensorboard=True,
      # the discriminator's share: updates per iteration, and first iterations that train it alone
      # (the policy's rewards are near-noise until it separates expert from policy samples)
      disc_steps=1, disc_warmup_iterations=0,
      fast_compile=False,             # XLA opt level 0 for the iteration (CPU smoke runs: faster compile)
      # the discriminator stage's loss, rewards (Table 2 ablations) and GAE; the policy's social PPO + BC
      **dataclasses.asdict(DiscLossConfig()), **dataclasses.asdict(PolicyLossConfig()),
      # the BC term's tokenization: SMART's noisy one (k > 1) for a policy pretrained with it (bc_nano_synthetic: 16)
      bc_token_noise_k=GailSpec.bc_noise_k, bc_token_noise_temperature=GailSpec.bc_noise_temperature,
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
  elif v == "policy_backbone":
    if c.disc.kind != "ps_gail":
      raise ValueError(f"GAIL config variant 'policy_backbone' needs disc.kind='ps_gail', not {c.disc.kind!r} "
                       f"(use configs/ps_gail.py)")
    c.disc.backbone = "policy"
  elif v == "womd":
    c.data = womd_data_config()  # as configs/bc_tiny_womd.py, so its checkpoint restores
    c.model = model_config("tiny")
    c.model.vocab_size = c.tokens.vocab_size
    c.model.dropout = 0.0
    c.disc.update(disc_section(128, 8, 16, c.disc.kind))
    c.gail.update(dict(global_batch=80, num_iterations=2 * (487_002 // 80),  # 2 epochs of the training split
                       eval_every=500, eval_num_scenes=880, eval_batch=80, checkpoint_every=500))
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
    raise ValueError(f"unknown GAIL config variant {v!r} (choose from {', '.join(VARIANTS)})")


def parse_arg(arg: str | None) -> tuple[str, tuple[str, ...]]:
  """`ROOT[,VARIANT...]` or `VARIANT[,VARIANT...]` -> (cache root, variants in application order).

  The first token is the root unless it names a variant; later tokens must name variants.
  Raises ValueError on an unknown variant or a contradictory pair (`EXCLUSIVE`)."""
  tokens = (arg or "").split(",")
  root = "cache"
  if tokens[0] not in VARIANTS:
    root, tokens = tokens[0] or root, tokens[1:]
  names = [t for t in tokens if t]  # tolerate "ROOT," and "a,,b"
  for t in names:
    if t not in VARIANTS:
      raise ValueError(f"unknown GAIL config variant {t!r} (choose from {', '.join(VARIANTS)})")
  for group in EXCLUSIVE:
    hit = sorted({t for t in names if t in group}, key=names.index)
    if len(hit) > 1:
      raise ValueError(f"GAIL config variants {hit[0]!r} and {hit[1]!r} contradict each other (choose one)")
  # Presets rewrite whole sections: first, so the other variants' fields survive in any order.
  ordered = [t for t in names if t in PRESETS] + [t for t in names if t not in PRESETS]
  return root, tuple(dict.fromkeys(ordered))


def gail_config(arg: str | None, kind: str = "decomposed") -> ml_collections.ConfigDict:
  """The full config: data / tokens / model (as the BC configs, so the BC checkpoint restores),
  disc, rollout (training rollouts: full softmax at temperature 1, so PPO's log-probs are the
  sampling distribution's), eval_rollout (the WOSAC sampler: top-48) and gail.

  arg: `ROOT[,VARIANT...]` (`parse_arg`); kind: "decomposed" or "ps_gail" (disc.kind)."""
  import os

  root, variants = parse_arg(arg)
  c = ml_collections.ConfigDict()
  c.data = default_data_config()
  c.tokens = synthetic_tokens_config()  # as configs/bc_nano.py, so its checkpoint restores
  c.model = model_config("nano")
  c.model.vocab_size = c.tokens.vocab_size
  c.model.dropout = 0.0
  c.disc = disc_section(64, 4, 8, kind)
  # 128 within 20 m: as nano's map->agent cap, binding for 0.7 % of targets on the demo's scenes.
  c.disc.update(dict(time_window=4, pl2a_radius=20.0, k_map_agent=128, num_freq_bands=16, mlp_width=64))
  c.rollout = rollout_config()
  c.rollout.update(dict(num_rollouts=2, distribution="full", temperature=1.0))
  c.eval_rollout = rollout_config()
  c.eval_rollout.num_rollouts = 8
  c.gail = gail_section()
  for v in variants:
    _apply_variant(c, v)
  c.gail.train_cache = os.path.join(root, "training")
  c.gail.eval_cache = os.path.join(root, "validation")
  return c

