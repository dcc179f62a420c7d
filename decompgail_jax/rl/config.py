"""The static loss settings of the GAIL iteration's two training stages, as frozen, hashable dataclasses.

`DiscLossConfig` is what the discriminator stage reads (its loss, the rewards from its scores, GAE);
`PolicyLossConfig` is what the policy stage reads (PPO + value + BC). Each field is a key of
`config.gail` (train/gail_config.py's `gail_section` takes its defaults from here) and
`from_config(g)` reads its own fields from that section (`configlib.dataclass_from`). Both are jit
statics, so a stage compiles once per value of its own config.
"""
from __future__ import annotations

import dataclasses

from decompgail_jax.configlib import dataclass_from
from decompgail_jax.rl.rewards import WEIGHTINGS as SOCIAL_WEIGHTINGS

INTERACTION_WEIGHTINGS = ("decay", "mean")
PENALTIES = ("none", "wgan_gp", "r1", "r2")


@dataclasses.dataclass(frozen=True)
class DiscLossConfig:
  """Discriminator loss, rewards and GAE (paper Table 2's ablation switches, Table 3's values)."""
  scene_realism: bool = True           # the scene-realism term S in the loss and the reward
  interaction_realism: bool = True     # the interaction-realism terms I_ij (decomposed discriminator only)
  interaction_weighting: str = "decay"  # decay: w_ij = w_alpha exp(-d/w_beta); mean: 1/|N_i|
  social_weighting: str = "decay"      # decay: lambda_ij = lambda_alpha exp(-d/lambda_beta); mean; none
  w_alpha: float = 10.0
  w_beta: float = 2.5                  # metres
  lambda_alpha: float = 1.0
  lambda_beta: float = 2.5             # metres
  social_k: int = 0                    # social reward's neighbour count (<= 0: every agent within social_radius)
  social_radius: float = 60.0          # metres
  gradient_penalty: str = "none"       # one of PENALTIES, on the discriminator's continuous inputs (appendix B)
  gp_weight: float = 1.0
  gamma: float = 0.99                  # GAE discount over the 16 decisions
  gae_lambda: float = 0.95
  normalize_advantages: bool = True    # per batch, over valid agent steps

  def __post_init__(self):
    if self.interaction_weighting not in INTERACTION_WEIGHTINGS:
      raise ValueError(f"gail.interaction_weighting={self.interaction_weighting!r} is not 'decay' or 'mean'")
    if self.social_weighting not in SOCIAL_WEIGHTINGS:
      raise ValueError(f"gail.social_weighting={self.social_weighting!r} is not 'decay', 'mean' or 'none'")
    if self.gradient_penalty not in PENALTIES:
      raise ValueError(f"gail.gradient_penalty={self.gradient_penalty!r} is not one of {PENALTIES}")

  @classmethod
  def from_config(cls, g) -> "DiscLossConfig":
    """From `config.gail` (a shared section: its other keys are not read)."""
    return dataclass_from(cls, g, name="gail", shared=True)


@dataclasses.dataclass(frozen=True)
class PolicyLossConfig:
  """The policy's loss: PPO clipped surrogate + value_weight x value + bc_weight x BC - entropy bonus."""
  clip: float = 0.2                    # PPO ratio clip
  value_weight: float = 1e-3
  bc_weight: float = 1.0               # the BC cross-entropy on the tokenized log
  entropy_weight: float = 0.0
  label_smoothing: float = 0.1         # of the BC term (as pretraining)
  unfreeze_map: bool = False           # train the map encoder too (appendix D); else its updates are 0

  @classmethod
  def from_config(cls, g) -> "PolicyLossConfig":
    """From `config.gail` (a shared section: its other keys are not read)."""
    return dataclass_from(cls, g, name="gail", shared=True)
