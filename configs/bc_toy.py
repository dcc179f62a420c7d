"""BC on the toy task (a small MLP on random features): a smoke test of the training machinery.

  bin/train_bc --config configs/bc_toy.py --workdir /tmp/bc_toy train.num_steps=20
"""
from decompgail_jax.train.toy import toy_bc_config


def get_config(arg=None):
  del arg
  cfg = toy_bc_config()
  cfg.train.progress = True
  return cfg
