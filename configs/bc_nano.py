"""BC pretraining of the nano preset (~1M params) on the synthetic world's cache.

  bin/train_bc --config configs/bc_nano.py:CACHE_ROOT --workdir runs/bc_nano

CACHE_ROOT holds `training/` and `validation/` caches written by bin/preprocess. Variants:
`:CACHE_ROOT,tiny` / `,mini` pick another model preset. Everything is overridable, e.g.
`train.global_batch=32 train.grad_accum_steps=2 train.num_steps=20000`.
"""
import os

import ml_collections

from decompgail_jax.data.config import default_data_config
from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import synthetic_tokens_config
from decompgail_jax.train.bc import default_train_config


def get_config(arg=None):
  root, _, preset = (arg or "cache").partition(",")
  c = ml_collections.ConfigDict()
  c.data = default_data_config()
  c.tokens = synthetic_tokens_config()  # the committed vocabulary of the synthetic world
  c.model = model_config(preset or "nano")
  c.model.vocab_size = c.tokens.vocab_size
  c.train = default_train_config()
  c.train.update(dict(train_cache=os.path.join(root, "training"), eval_cache=os.path.join(root, "validation"),
                      global_batch=8, num_steps=5000, warmup_steps=0, log_every=50, eval_every=500,
                      checkpoint_every=500, eval_max_batches=8))
  return c
