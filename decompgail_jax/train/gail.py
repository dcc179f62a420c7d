"""DecompGAIL / PS-GAIL fine-tuning: the train state, the iteration (three jitted stages) and the loop.

One iteration (paper Algorithm 1, Table 3: fresh rollouts every step, one update each):
  1. rollouts of the current policy (the rollout engine, full softmax at temperature 1),
  2. one discriminator update (its own AdamW, lr 1e-4) on expert vs policy sequences,
  3. rewards from the discriminator's scores (before its update, as Algorithm 1 orders it),
     social rewards, GAE over the 16 decisions,
  4. one PPO + value + BC update of the policy (AdamW lr 5e-5, wd 0.01; the map encoder frozen
     by optax masking unless `gail.unfreeze_map`).
Stages 1 / 2-3 / 4 are jitted separately over a ('data',) mesh (`make_iteration_fn`): scene
batch sharded, state replicated, params and optimizer states donated.

This module gathers the public names of its parts: `gail_spec` (state, spec, optimizers),
`gail_step` (the pure iteration), `gail_stages` (the jitted stages, lowering, precompile),
`gail_init` (shapes and the initial state), `gail_eval` (evaluation), `gail_train` (the loop,
over `train.loop`) and `gail_run` (restored runs for research code).

`train_and_evaluate(config, workdir, init)` restores a BC checkpoint (`init`, a bin/train_bc
workdir) to start, or resumes from the newest checkpoint in `workdir` exactly: the state holds
both params, both optimizer states, the step and the loop key; iteration n uses
fold_in(key, n) and the n-th training batch.

JSONL keys (every `log_every` iterations): disc/{expert,policy}_{scene,inter}_{mean,std} (scores
in [0, 1]; PS-GAIL has no inter keys and its "scene" is D), disc/policy_score_{mean,std} (S, or
D), disc/loss, disc/bce, disc/gp, reward/mean, reward/std (the social reward PPO optimises),
reward/agent_mean, ppo/{clip_fraction,approx_kl,entropy,value_loss,policy_loss}, bc/loss,
steps_per_sec; every `eval_every`: eval/<WOSAC field> and eval/<bucket> on a fixed validation subset.
"""
from decompgail_jax.train.gail_eval import evaluate_policy, load_eval_scenes
from decompgail_jax.train.gail_init import abstract_inputs, initial_state, template_inputs
from decompgail_jax.train.gail_run import GailRun, load_run, score_batch
from decompgail_jax.train.gail_spec import GailSpec, GailState, disc_tx, init_state, policy_tx
from decompgail_jax.train.gail_stages import (abstract_batch, lower_stages, make_iteration_fn, neighbour_limit,
                                              precompile, stage_specs)
from decompgail_jax.train.gail_step import (collect, collect_with_rollouts, disc_update, gail_iteration, iteration_keys,
                                            policy_update, score_stats)
from decompgail_jax.train.gail_train import GailResult, check_gail_config, train_and_evaluate
from decompgail_jax.train.loop import StopSignals, TrainingDivergedError

__all__ = [
    "GailState", "GailSpec", "policy_tx", "disc_tx", "init_state",
    "score_stats", "iteration_keys", "collect", "collect_with_rollouts", "disc_update", "policy_update",
    "gail_iteration",
    "neighbour_limit", "stage_specs", "make_iteration_fn", "lower_stages", "abstract_batch", "precompile",
    "abstract_inputs", "template_inputs", "initial_state",
    "load_eval_scenes", "evaluate_policy",
    "GailResult", "check_gail_config", "train_and_evaluate", "StopSignals", "TrainingDivergedError",
    "GailRun", "load_run", "score_batch",
]
