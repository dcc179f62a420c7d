"""The paper's real-WOMD BC setting: SMART-tiny (~7M params) with CAT-K's `pre_bc` schedule.

  bin/train_bc --config configs/bc_tiny_womd.py:CACHE_ROOT --workdir runs/bc_tiny

Reference (smart_catk.md 7.1): AdamW lr 5e-4, weight decay 0.01, cosine to 1% over 64 epochs,
no warm-up, clip 0.5, label smoothing 0.1, dropout 0.1, batch 10 scenes x 8 GPUs = 80, seed 817.
One WOMD training epoch is ~487k scenarios / 80 = ~6.1k updates, so 64 epochs = ~390k updates.
Validation every epoch on 10 % of the validation split (~44k scenarios -> 55 batches of 80).
CACHE_ROOT holds `training/` and `validation/` caches from bin/preprocess with configs/data_womd.py.
The global batch stays 80 on any hardware: on fewer devices raise train.grad_accum_steps
(e.g. 1 GPU: train.grad_accum_steps=8 -> 10 scenes per micro step).
"""
import os

import ml_collections

from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import tokens_config
from decompgail_jax.train.bc import default_train_config
from decompgail_jax.data.config import womd_data_config



def get_config(arg=None):
  root = arg or "cache"
  c = ml_collections.ConfigDict()
  c.data = womd_data_config()
  c.tokens = tokens_config()
  c.model = model_config("tiny")
  c.model.vocab_size = c.tokens.vocab_size
  c.train = default_train_config()
  updates_per_epoch = 487_002 // 80
  c.train.update(dict(
      train_cache=os.path.join(root, "training"), eval_cache=os.path.join(root, "validation"),
      global_batch=80, grad_accum_steps=1, num_steps=64 * updates_per_epoch, learning_rate=5e-4,
      min_lr_ratio=0.01, warmup_steps=0, clip_norm=0.5, label_smoothing=0.1, seed=817,
      log_every=100, eval_every=updates_per_epoch, checkpoint_every=1000, eval_max_batches=55, keep=3))
  return c
