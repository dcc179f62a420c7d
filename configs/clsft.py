"""CAT-K's closed-loop SFT (smart_catk.md 7.2) of the shipped BC policy, as a BC run whose training
chain is the policy's own rollout (`train.closed_loop_k`: each decision the top-32 token nearest the
log; the targets lead back to the log; no label smoothing, lr 5e-5 decaying to 5 %):

  bin/train_clsft --config configs/clsft.py:data/cache --init bc_nano_synthetic --workdir runs/clsft
  bin/eval_policy --checkpoint runs/clsft --cache data/cache/validation --num-scenes 32 --top-k 5 --out runs/clsft/eval

ROOT (default data/cache, bin/demo's and bin/study's caches) holds `training/` and `validation/`;
the data, tokens and model sections are the shipped policy's (configs/bc_shipped.py). CAT-K also freezes
the map encoder and the embeddings; here every parameter trains.
"""
from decompgail_jax.configlib import load_config


def get_config(arg=None):
  root = arg or "data/cache"
  # The shipped policy's data, tokens and model sections (and its first stage's train section).
  c = load_config(f"configs/bc_shipped.py:{root}")
  c.train.update(dict(init_checkpoint="bc_nano_synthetic", closed_loop_k=32, label_smoothing=0.0,
                      global_batch=4, num_steps=400, learning_rate=5e-5, min_lr_ratio=0.05, warmup_steps=0,
                      log_every=10, eval_every=100, eval_max_batches=8, checkpoint_every=50, keep=8, keep_best=1))
  return c
