"""The PS-GAIL baseline (paper section 4.2, eq. 3): one local discriminator D = sigmoid(MLP(agent_t^i))
on the full temporal -> map -> agent-agent features; everything else as configs/decompgail.py.

  bin/train_gail --config configs/ps_gail.py:CACHE_ROOT,k5 --init runs/bc_nano --workdir runs/ps_gail_k5

Neighbour-count variants of the stability study (Figure 3): `all` (default: every agent within
60 m), `k5`, `k10` (or disc.k_neighbours=N). Also `womd`, `wgan_gp` / `r1` / `r2`, `no_social`, ...
"""

from decompgail_jax.train.gail_config import gail_config
from decompgail_jax.data.config import womd_data_config



def get_config(arg=None):
  c = gail_config(arg, "ps_gail")
  if "womd" in (arg or "").split(","):
    c.data = womd_data_config()  # as configs/bc_tiny_womd.py, so its checkpoint restores
  return c
