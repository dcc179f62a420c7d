"""DecompGAIL fine-tuning of a BC-pretrained policy (paper section 4.2, Algorithm 1, Table 3).

  bin/train_gail --config configs/decompgail.py:CACHE_ROOT --init runs/bc_nano --workdir runs/decompgail

CACHE_ROOT holds the `training/` and `validation/` caches of bin/preprocess (default "cache").
The default is the synthetic-world preset (SMART-nano, 8 scenes per iteration, 2 rollouts each,
sized for a CPU); `:CACHE_ROOT,womd` gives the paper's real-WOMD settings (SMART-tiny, batch 80,
1 fresh rollout per scene and step, 32 evaluation rollouts). Ablations (Table 2), one override each:
`:CACHE_ROOT,no_scene` (or gail.scene_realism=False), `no_interaction` (gail.interaction_realism=False),
`mean_interaction` (gail.interaction_weighting=mean), `no_social` (gail.social_weighting=none),
`mean_social` (gail.social_weighting=mean); gradient penalties `wgan_gp` / `r1` / `r2`
(gail.gradient_penalty=...); `unfreeze_map` (appendix D). Variants combine: `:ROOT,womd,no_scene`.
config.model / tokens / data must match the BC run's (they default to configs/bc_nano.py's).
"""

from decompgail_jax.train.gail_config import gail_config
from decompgail_jax.data.config import womd_data_config



def get_config(arg=None):
  c = gail_config(arg, "decomposed")
  if "womd" in (arg or "").split(","):
    c.data = womd_data_config()  # as configs/bc_tiny_womd.py, so its checkpoint restores
  return c
