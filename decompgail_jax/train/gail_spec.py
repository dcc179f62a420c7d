"""The GAIL train state and static spec: `GailState`, `GailSpec` (it keys the compiled stages), both optimizers."""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from decompgail_jax.errors import UserError
from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.train import optim


@flax.struct.dataclass
class GailState:
  """Everything a GAIL run needs to continue exactly (replicated over the mesh).

  step: i32 [] iterations done; policy_params / disc_params: pytrees; policy_opt_state /
  disc_opt_state: their optimizer states; key: typed key [] (iteration n uses fold_in(key, n)).
  """
  step: jax.Array
  policy_params: Any
  policy_opt_state: Any
  disc_params: Any
  disc_opt_state: Any
  key: jax.Array


@dataclasses.dataclass(frozen=True)
class GailSpec:
  """Every static setting of the jitted iteration (hashable: it keys the compiled-function cache)."""
  model: ModelConfig
  disc: disc_lib.DiscConfig
  rollout: RolloutConfig
  # two fields, as the two optimizers: each belongs to one stage, which `stage_specs` keeps whole
  disc_loss: DiscLossConfig      # the discriminator stage's: its loss, rewards, GAE
  policy_loss: PolicyLossConfig  # the policy stage's: PPO + value + BC
  policy_optim: optim.OptimConfig
  disc_optim: optim.OptimConfig
  heading_threshold: float = 1.5
  bc_noise_k: int = 1                # the BC term's noisy tokenization (gail.bc_token_noise_k; 1: off)
  bc_noise_temperature: float = 0.2

  @classmethod
  def from_config(cls, config: ml_collections.ConfigDict) -> "GailSpec":
    g = config.gail
    try:
      return cls(model=ModelConfig.from_config(config.model), disc=disc_lib.DiscConfig.from_config(config.disc),
                 rollout=RolloutConfig.from_config(config.rollout),
                 disc_loss=DiscLossConfig.from_config(g), policy_loss=PolicyLossConfig.from_config(g),
                 policy_optim=optim.OptimConfig.from_config(g.policy_optim, int(g.num_iterations)),
                 disc_optim=optim.OptimConfig.from_config(g.disc_optim, int(g.num_iterations)),
                 heading_threshold=float(config.tokens.heading_threshold),
                 # absent from the configs of runs older than the noisy BC term
                 bc_noise_k=int(g.get("bc_token_noise_k", cls.bc_noise_k)),
                 bc_noise_temperature=float(g.get("bc_token_noise_temperature", cls.bc_noise_temperature)))
    except (ValueError, TypeError) as e:
      raise UserError(f"config: {e}") from None


def policy_tx(spec: GailSpec) -> optax.GradientTransformation:
  """The policy's AdamW; with a frozen map encoder its params get exactly zero updates (no decay)."""
  tx = optim.make_optimizer(spec.policy_optim)
  if spec.policy_loss.unfreeze_map:
    return tx
  labels = lambda params: {k: jax.tree.map(lambda _: "frozen" if k == "map_encoder" else "train", v)
                           for k, v in params.items()}
  return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def disc_tx(spec: GailSpec) -> optax.GradientTransformation:
  return optim.make_optimizer(spec.disc_optim)


def init_state(policy_params, disc_params, spec: GailSpec, key) -> GailState:
  """Pure: both optimizer states initialised, step 0."""
  return GailState(step=jnp.zeros((), jnp.int32), policy_params=policy_params,
                   policy_opt_state=policy_tx(spec).init(policy_params), disc_params=disc_params,
                   disc_opt_state=disc_tx(spec).init(disc_params), key=key)
