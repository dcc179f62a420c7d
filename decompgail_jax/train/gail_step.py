"""One GAIL iteration as pure functions: collect (rollouts), disc_update (rewards, GAE), policy_update.

`gail_stages` jits them as three stages over a mesh; `gail_iteration` chains them in one function.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.rl import gae as gae_lib
from decompgail_jax.rl import gail_batch as gb
from decompgail_jax.rl import ppo
from decompgail_jax.sim import rollout as rollout_lib
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train.gail_spec import GailSpec, GailState, disc_tx, policy_tx


def _mean_std(x, mask):
  m = ppo.masked_mean(x, mask)
  return m, jnp.sqrt(ppo.masked_mean((x - m) ** 2, mask))


def score_stats(expert: gb.Scores, policy: gb.Scores) -> dict:
  """disc/* score statistics (sigmoid of the logits, over valid agent steps / pairs)."""
  out = {}
  for who, s in (("expert", expert), ("policy", policy)):
    out[f"disc/{who}_scene_mean"], out[f"disc/{who}_scene_std"] = _mean_std(jax.nn.sigmoid(s.scene_logit), s.valid)
    if s.inter_logit is not None:
      out[f"disc/{who}_inter_mean"], out[f"disc/{who}_inter_std"] = _mean_std(jax.nn.sigmoid(s.inter_logit),
                                                                              s.pair_mask)
  out["disc/policy_score_mean"] = out["disc/policy_scene_mean"]
  out["disc/policy_score_std"] = out["disc/policy_scene_std"]
  return out


def iteration_keys(state_key, step):
  """(rollout key, gradient-penalty key) of iteration `step`: fold_in(key, step), split."""
  k_roll, k_gp = jax.random.split(jax.random.fold_in(state_key, step))
  return k_roll, k_gp


def collect(policy_params, batch, table: agent_tok.VocabTable, key, *, spec: GailSpec) -> gb.SceneData:
  """Stage 1: rollouts of the current policy on the batch and the GAIL inputs of each scene."""
  return collect_with_rollouts(policy_params, batch, table, key, spec=spec)[0]


def collect_with_rollouts(policy_params, batch, table: agent_tok.VocabTable, key, *, spec: GailSpec
                          ) -> tuple[gb.SceneData, rollout_lib.RolloutOutput]:
  """`collect`, and the rollouts themselves (their 10 Hz poses: what `score_batch` returns)."""
  model = SmartPolicy(spec.model)
  scenes = batch.scene
  ro = rollout_lib.rollout(policy_params, model, scenes, rollout_lib.scene_keys(key, scenes.scenario_index),
                           spec.rollout, table)
  if spec.bc_noise_k > 1:  # fold_in: the rollout keys stay those of runs without BC noise
    keys = jax.random.split(jax.random.fold_in(key, 0xBC), scenes.scenario_index.shape[0])
    data = jax.vmap(lambda s, r, ok, k: gb.prepare_scene(
        policy_params, model, table, s, r, ok, spec.heading_threshold,
        bc_noise=agent_tok.TokenNoise(k, spec.bc_noise_k, spec.bc_noise_temperature)))(scenes, ro, batch.mask, keys)
  else:
    data = jax.vmap(lambda s, r, ok: gb.prepare_scene(policy_params, model, table, s, r, ok,
                                                      spec.heading_threshold))(scenes, ro, batch.mask)
  return data, ro


def disc_update(disc_params, disc_opt_state, data: gb.SceneData, key, *, spec: GailSpec, limit=None):
  """Stages 2-3: one discriminator update; rewards from the scores before it, GAE.

  limit: None, or the discriminator's neighbour cap as an i32 scalar (`disc.runtime_k`).

  Returns (disc_params, disc_opt_state, advantages, returns [S, R, A, D], metrics, scored):
  scored = {"reward": the agent reward r [S, R, A, D], "policy": the rollouts' `gb.Scores`}, both
  from the discriminator before its update (what the figures colour agents by)."""
  disc = disc_lib.make_discriminator(spec.disc, spec.model)
  lc = spec.disc_loss
  (d_loss, d_aux), d_grads = jax.value_and_grad(gb.disc_loss, has_aux=True)(disc_params, disc, data, lc, key,
                                                                            limit)
  d_updates, d_opt = disc_tx(spec).update(d_grads, disc_opt_state, disc_params)
  disc_params = optax.apply_updates(disc_params, d_updates)

  r_agent, r_social = gb.rewards(d_aux["policy"], data.policy, lc)
  valid = data.valid_policy
  adv, ret = gae_lib.gae(r_social, data.old_value, jnp.zeros(valid.shape[:-1], jnp.float32), valid,
                         lc.gamma, lc.gae_lambda)
  if lc.normalize_advantages:
    adv = ppo.normalize_advantages(adv, valid)
  adv, ret = jax.lax.stop_gradient(adv), jax.lax.stop_gradient(ret)

  metrics = score_stats(d_aux["expert"], d_aux["policy"])
  r_mean, r_std = _mean_std(r_social, valid)
  metrics.update({
      "disc/loss": d_loss, "disc/bce": d_aux["bce"], "disc/gp": d_aux["gp"], "disc/grad_norm": optax.tree.norm(d_grads),
      "reward/mean": r_mean, "reward/std": r_std, "reward/agent_mean": ppo.masked_mean(r_agent, valid),
  })
  for k in ("scene_loss", "inter_loss"):
    if k in d_aux:
      metrics[f"disc/{k}"] = d_aux[k]
  return disc_params, d_opt, adv, ret, metrics, {"reward": r_agent, "policy": d_aux["policy"]}


def policy_update(policy_params, policy_opt_state, data: gb.SceneData, adv, ret, *, spec: GailSpec):
  """Stage 4: one PPO + value + BC update of the policy. Returns (params, opt_state, metrics)."""
  model = SmartPolicy(spec.model)
  (p_loss, p_aux), p_grads = jax.value_and_grad(gb.policy_loss, has_aux=True)(
      policy_params, model, data, adv, ret, spec.policy_loss, spec.rollout)
  p_updates, p_opt = policy_tx(spec).update(p_grads, policy_opt_state, policy_params)
  policy_params = optax.apply_updates(policy_params, p_updates)
  metrics = {
      "ppo/clip_fraction": p_aux["clip_fraction"], "ppo/approx_kl": p_aux["approx_kl"],
      "ppo/entropy": p_aux["entropy"], "ppo/value_loss": p_aux["value_loss"], "ppo/policy_loss": p_aux["policy_loss"],
      "ppo/loss": p_loss, "ppo/grad_norm": optax.tree.norm(p_grads), "bc/loss": p_aux["bc_loss"],
      "ppo/num_steps": jnp.sum(data.valid_policy.astype(jnp.float32)),
  }
  return policy_params, p_opt, metrics


def gail_iteration(state: GailState, batch, table: agent_tok.VocabTable, *, spec: GailSpec, disc_steps: int = 1,
                   train_policy: bool = True) -> tuple[GailState, dict]:
  """One fine-tuning iteration on a batch (loader `Batch`: scene [S, ...], mask [S]): the four
  stages in order, as one pure function (`make_iteration_fn` jits the stages separately).

  disc_steps: discriminator updates on the batch (the rewards come from the scores before the
  last); train_policy=False: a warm-up iteration, the discriminator alone learns."""
  k_roll, k_gp = iteration_keys(state.key, state.step)
  data = collect(state.policy_params, batch, table, k_roll, spec=spec)
  disc_params, d_opt = state.disc_params, state.disc_opt_state
  for _ in range(disc_steps):
    disc_params, d_opt, adv, ret, metrics, _ = disc_update(disc_params, d_opt, data, k_gp, spec=spec)
  policy_params, p_opt, p_metrics = state.policy_params, state.policy_opt_state, {}
  if train_policy:
    policy_params, p_opt, p_metrics = policy_update(policy_params, p_opt, data, adv, ret, spec=spec)
  new_state = state.replace(step=state.step + 1, policy_params=policy_params, policy_opt_state=p_opt,
                            disc_params=disc_params, disc_opt_state=d_opt)
  return new_state, {**metrics, **p_metrics}
