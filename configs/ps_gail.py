"""The PS-GAIL baseline (paper section 4.2, eq. 3): one local discriminator D = sigmoid(MLP(agent_t^i))
on the full temporal -> map -> agent-agent features; everything else as configs/decompgail.py.

  bin/train_gail --config configs/ps_gail.py:CACHE_ROOT,k5 --init runs/bc_nano --workdir runs/ps_gail_k5

Neighbour-count variants of the stability study (Figure 3): `all` (default: every agent within
60 m), `k5`, `k10` (or disc.k_neighbours=N). `policy_backbone` (disc.backbone=policy) builds the
discriminator as the paper describes it: the policy's agent decoder, initialised from the BC
checkpoint, with a binary head instead of the action head (`models.policy_discriminator`); the
default is a separate 2-block network. Also `womd`, `wgan_gp` / `r1` / `r2`, `no_social`, ... in
any order (see configs/decompgail.py and `decompgail_jax.train.gail_config`).
"""

from decompgail_jax.train.gail_config import gail_config


def get_config(arg=None):
  return gail_config(arg, "ps_gail")
