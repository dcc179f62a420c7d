"""The PS-GAIL baseline (paper section 4.2, eq. 3): one local discriminator D = sigmoid(MLP(agent_t^i))
on the full temporal -> map -> agent-agent features; everything else as configs/decompgail.py.

  bin/train_gail --config configs/ps_gail.py:CACHE_ROOT,k5 --init runs/bc_nano --workdir runs/ps_gail_k5

Neighbour-count variants of the stability study (Figure 3): `all` (default: every agent within
60 m), `k5`, `k10` (or disc.k_neighbours=N). Also `womd`, `wgan_gp` / `r1` / `r2`, `no_social`, ...
"""
import importlib.util
import os

from decompgail_jax.train.gail_config import gail_config


def _womd_data():
  path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data_womd.py")
  spec = importlib.util.spec_from_file_location("_data_womd", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config()


def get_config(arg=None):
  c = gail_config(arg, "ps_gail")
  if "womd" in (arg or "").split(","):
    c.data = _womd_data()  # as configs/bc_tiny_womd.py, so its checkpoint restores
  return c
