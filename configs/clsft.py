"""CAT-K's closed-loop SFT (smart_catk.md 7.2) of the shipped BC policy, as a BC run whose training
chain is the policy's own rollout (`train.closed_loop_k`: each decision the top-32 token nearest the
log; the targets lead back to the log; no label smoothing, lr 5e-5 decaying to 5 %):

  bin/train_bc --config configs/clsft.py:data/cache --workdir runs/clsft
  bin/eval_policy --checkpoint runs/clsft --cache data/cache/validation --num-scenes 32 --top-k 5 --out runs/clsft/eval

ROOT (default data/cache, bin/demo's and bin/study's caches) holds `training/` and `validation/`;
the data and model sections are the shipped policy's (configs/bc_shipped.py). CAT-K also freezes
the map encoder and the embeddings; here every parameter trains.
"""
import os

import ml_collections

from decompgail_jax.data.config import default_data_config
from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import synthetic_tokens_config
from decompgail_jax.train.bc import default_train_config


def get_config(arg=None):
  root = arg or "data/cache"
  c = ml_collections.ConfigDict()
  c.data = default_data_config()
  c.tokens = synthetic_tokens_config()
  c.model = model_config("nano")
  c.model.vocab_size = c.tokens.vocab_size
  c.train = default_train_config()
  c.train.train_cache, c.train.eval_cache = os.path.join(root, "training"), os.path.join(root, "validation")
  c.data.max_agents = 32        # the shipped policy's scene sizes
  c.data.max_map_tokens = 512
  c.train.update(dict(init_checkpoint="bc_nano_synthetic", closed_loop_k=32, label_smoothing=0.0,
                      global_batch=4, num_steps=400, learning_rate=5e-5, min_lr_ratio=0.05, warmup_steps=0,
                      log_every=10, eval_every=100, eval_max_batches=8, checkpoint_every=50, keep=8, keep_best=1))
  return c
