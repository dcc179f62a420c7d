"""DecompGAIL fine-tuning of a BC-pretrained policy (paper section 4.2, Algorithm 1, Table 3).

  bin/train_gail --config configs/decompgail.py:CACHE_ROOT --init runs/bc_nano --workdir runs/decompgail

CACHE_ROOT holds the `training/` and `validation/` caches of bin/preprocess (default "cache"); it
may be left out (`:womd,no_scene`), and a later token that is not a variant name is an error.
The default is the synthetic-world preset (SMART-nano, 8 scenes per iteration, 2 rollouts each,
sized for a CPU); `:CACHE_ROOT,womd` gives the paper's real-WOMD settings (SMART-tiny, batch 80,
1 fresh rollout per scene and step, 32 evaluation rollouts on 880 validation scenes every 500
iterations, configs/data_womd.py's data section). Ablations (Table 2), one override each:
`:CACHE_ROOT,no_scene` (or gail.scene_realism=False), `no_interaction` (gail.interaction_realism=False),
`mean_interaction` (gail.interaction_weighting=mean), `no_social` (gail.social_weighting=none),
`mean_social` (gail.social_weighting=mean); gradient penalties `wgan_gp` / `r1` / `r2`
(gail.gradient_penalty=...); `unfreeze_map` (appendix D). Variants combine in any order
(`:ROOT,womd,no_scene` == `:ROOT,no_scene,womd`); contradictory ones (`womd,tiny`, `r1,r2`,
`no_social,mean_social`, ...) are an error. See `decompgail_jax.train.gail_config`.
config.model / tokens / data must match the BC run's (they default to configs/bc_nano.py's).
"""

from decompgail_jax.train.gail_config import gail_config


def get_config(arg=None):
  return gail_config(arg, "decomposed")
