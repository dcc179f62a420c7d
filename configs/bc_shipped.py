"""The recipe of the shipped BC policy (`decompgail_jax/assets/bc_nano_synthetic/`): SMART-nano on
6000 synthetic training scenes with the demo's scene sizes, so bin/demo's caches take it as is, in
two stages: 1200 updates of plain teacher forcing, then 800 with SMART's noisy tokenization
(`:ROOT,noise`: sample among the 16 nearest tokens, logits -distance / 0.2 m, warm-started from
stage 1), which taught the policy to recover from its own drift (closed-loop meta-metric 0.685 ->
0.751 on 32 validation scenes x 32 top-5 rollouts; offroad 0.349 -> 0.280).

  bin/make_synthetic --output data/synthetic_bc --split train --num-scenarios 6000 --seed 0 --shards 12 --max-tracks 32
  bin/make_synthetic --output data/synthetic_bc --split val --num-scenarios 32 --seed 0 --max-tracks 32
  bin/preprocess --input 'data/synthetic_bc/train.tfrecord*' --output data/cache_bc/training --split training --config configs/bc_shipped.py
  bin/preprocess --input 'data/synthetic_bc/val.tfrecord*' --output data/cache_bc/validation --split validation --config configs/bc_shipped.py
  bin/train_bc --config configs/bc_shipped.py:data/cache_bc --workdir runs/bc_shipped                 # 84 min here
  bin/train_bc --config configs/bc_shipped.py:data/cache_bc,noise --workdir runs/bc_noise            # 57 min here

Stage `wide` (`:ROOT,wide`; not yet shipped, docs/bc_recipe.md): 600 more noisy updates from the
shipped policy with the agent-agent graph widened to 60 m, K 32 (the mini / tiny radius). SMART-nano's
20 m hides a moving vehicle's leader (the synthetic drivers keep 21-58 m at > 8 m/s), and most of
the shipped policy's collisions are rear-ends whose leader was outside it 2-3 s before.

  bin/train_bc --config configs/bc_shipped.py:data/cache_bc,wide --workdir runs/bc_wide              # 60 min here

The same graph from the start, in the 2.5 h budget (K 32 costs ~5.1 s per update here against 4.2),
stages `wide_plain` (800 plain updates; the narrow stage 1 had flattened by 600) and `wide_noise`:

  bin/train_bc --config configs/bc_shipped.py:data/cache_bc,wide_plain --workdir runs/bc_wide_plain
  bin/train_bc --config configs/bc_shipped.py:data/cache_bc,wide_noise --workdir runs/bc_wide_noise

The validation split is the demo's (seed 0, 32 scenes); the training split's first 400 scenes are
the demo's training split. Checkpoints every 200 updates are all kept (the learning curve's
closed-loop points are evaluated from them).
"""
import os

import ml_collections

from decompgail_jax.data.config import default_data_config
from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import synthetic_tokens_config
from decompgail_jax.train.bc import default_train_config


def get_config(arg=None):
  root, _, stage = (arg or "").partition(",")
  root = root or "data/cache_bc"
  stages = ("noise", "wide", "wide_plain", "wide_noise")
  if stage and stage not in stages:
    raise ValueError(f"unknown bc_shipped stage {stage!r} (choose from {', '.join(stages)})")
  c = ml_collections.ConfigDict()
  c.data = default_data_config()
  c.tokens = synthetic_tokens_config()
  c.model = model_config("nano")
  c.model.vocab_size = c.tokens.vocab_size
  c.train = default_train_config()
  c.train.train_cache, c.train.eval_cache = os.path.join(root, "training"), os.path.join(root, "validation")
  c.data.max_agents = 32        # the demo's scene sizes (configs/demo.py data_overrides)
  c.data.max_map_tokens = 512
  c.train.update(dict(global_batch=4, num_steps=1200, learning_rate=1e-3, warmup_steps=100, min_lr_ratio=0.01,
                      log_every=25, eval_every=200, eval_max_batches=8, checkpoint_every=200, keep=8, keep_best=1))
  if stage == "noise":
    c.train.update(dict(init_checkpoint="runs/bc_shipped", init_step=1200, token_noise_k=16, token_noise_temperature=0.2,
                        num_steps=800, learning_rate=5e-4, warmup_steps=50))
  if stage.startswith("wide"):
    # SMART-nano's 20 m hides a moving vehicle's leader; the parameter tree does not depend on radii or K
    c.model.update(dict(a2a_radius=60.0, k_agent_agent=32))
  if stage == "wide":
    c.train.update(dict(init_checkpoint="bc_nano_synthetic", init_step=800, token_noise_k=16, token_noise_temperature=0.2,
                        num_steps=600, learning_rate=5e-4, warmup_steps=50, checkpoint_every=100, eval_every=100))
  if stage == "wide_plain":
    c.train.num_steps = 800
  if stage == "wide_noise":
    c.train.update(dict(init_checkpoint="runs/bc_wide_plain", init_step=800, token_noise_k=16, token_noise_temperature=0.2,
                        num_steps=800, learning_rate=5e-4, warmup_steps=50))
  return c
