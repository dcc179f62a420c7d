"""bin/eval_policy: closed-loop WOSAC 2025 metrics of a policy's checkpoints on a validation cache.

  bin/eval_policy --checkpoint runs/bc_shipped --cache data/cache_bc/validation --steps all \\
                  --num-scenes 32 --num-rollouts 32 --out runs/bc_shipped/closed_loop

For each chosen checkpoint step (`all`, `latest`, `best` or a comma list) the policy rolls out the
first N scenes of the cache (R rollouts each, the WOSAC sampler of `sim.config.rollout_config`
unless --top-k / --temperature say otherwise) and the JAX metrics score them. One JSON per step,
`OUT/step_<N>.json` (the metrics plus what was scored); a step whose JSON matches the request is
reused, so a stopped run resumes. --checkpoint also takes a shipped policy's name
(`decompgail_jax.pretrained.NAMES`). --baselines also scores the demo's baselines on the same scenes
(`OUT/baseline_<kind>.json`: log replay, tokenized log, stand-still, constant velocity). The output
ends with a table of the baselines and the steps.
"""
from __future__ import annotations

import json
import os

from decompgail_jax.cli.common import make_parser, run

ROWS = ("realism_meta_metric", "min_ade", "simulated_collision_rate", "simulated_offroad_rate",
        "kinematic_metrics", "interactive_metrics", "map_based_metrics")


def _steps(arg: str, available: list[int], best: int | None) -> list[int]:
  from decompgail_jax.errors import UserError
  if arg == "all":
    return available
  if arg == "latest":
    return available[-1:]
  if arg == "best":
    return [best if best is not None else available[-1]]
  try:
    want = [int(s) for s in arg.split(",") if s]
  except ValueError:
    raise UserError(f"--steps {arg!r}: expected all, latest, best or a comma list of integers") from None
  missing = sorted(set(want) - set(available))
  if missing:
    raise UserError(f"--steps: checkpoint steps {missing} not found (available: {available})")
  return want


def main(argv) -> int:
  p = make_parser("eval_policy", __doc__.splitlines()[0])
  p.add_argument("--checkpoint", required=True, help="a bin/train_bc workdir (or checkpoints/ folder) or a shipped name")
  p.add_argument("--cache", required=True, help="bin/preprocess cache folder of the scenes to roll out")
  p.add_argument("--steps", default="latest", help="all, latest (default), best or a comma list")
  p.add_argument("--num-scenes", type=int, default=32)
  p.add_argument("--num-rollouts", type=int, default=32)
  p.add_argument("--top-k", type=int, default=None, help="sampler top-k (default: the WOSAC sampler's 48)")
  p.add_argument("--temperature", type=float, default=None)
  p.add_argument("--seed", type=int, default=17)
  p.add_argument("--batch", type=int, default=2, help="scenes per rollout call")
  p.add_argument("--threads", type=int, default=2, help="rollout calls in flight")
  p.add_argument("--out", required=True, help="folder of the per-step JSON files")
  p.add_argument("--baselines", action="store_true", help="also score the baselines on the same scenes")
  a = p.parse_args(argv)
  import ml_collections

  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.errors import UserError
  from decompgail_jax.models.policy import SmartPolicy
  from decompgail_jax.models.presets import ModelConfig
  from decompgail_jax.sim.config import RolloutConfig, rollout_config
  from decompgail_jax.tokens import agent as agent_tok
  from decompgail_jax.train import checkpointing
  from decompgail_jax.train.smart_task import load_vocabulary

  if a.num_scenes < 1 or a.num_rollouts < 1 or a.batch < 1 or a.threads < 1:
    raise UserError("--num-scenes, --num-rollouts, --batch and --threads must be >= 1")
  ckpt_dir = checkpointing.resolve_checkpoint(a.checkpoint)
  available, best = checkpointing.list_steps(ckpt_dir)
  steps = _steps(a.steps, available, best)
  config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(ckpt_dir, steps[-1]))
  vocab = load_vocabulary(config.tokens)
  model = SmartPolicy(ModelConfig.from_config(config.model))
  table = agent_tok.vocab_table(vocab)
  rc = rollout_config()
  rc.num_rollouts = a.num_rollouts
  if a.top_k is not None:
    rc.top_k = a.top_k
  if a.temperature is not None:
    rc.temperature = a.temperature
  rcfg = RolloutConfig.from_config(rc)
  scenes, ids = pl.load_eval_scenes(a.cache, a.num_scenes)
  if len(ids) < a.num_scenes:
    raise UserError(f"{a.cache}: holds {len(ids)} scenes, fewer than --num-scenes {a.num_scenes}")
  os.makedirs(a.out, exist_ok=True)

  def cached(path, key, make):
    """The evaluation JSON at `path` if it scored `key`, else `make()` rollouts scored and written there."""
    if os.path.isfile(path):
      with open(path) as f:
        res = json.load(f)
      if res.get("demo") == key:
        return res
    return pl.evaluate(scenes, ids, make(), path, key=key)

  rows = []
  if a.baselines:
    for kind, label in pl.BASELINES:
      key = {"baseline": kind, "scenario_ids": list(ids), "num_rollouts": a.num_rollouts,
             "vocab_hash": vocab.content_hash}
      res = cached(os.path.join(a.out, f"baseline_{kind}.json"), key,
                   lambda k=kind: pl.baseline_rollouts(scenes, k, a.num_rollouts, table,
                                                       float(config.tokens.heading_threshold)))
      rows.append((label, res["buckets"]))
  for step in steps:
    key = {"checkpoint": os.path.abspath(ckpt_dir), "step": step, "scenario_ids": list(ids),
           "num_rollouts": a.num_rollouts, "seed": a.seed, "top_k": rcfg.top_k, "temperature": rcfg.temperature,
           "distribution": rcfg.distribution}

    def make(step=step):
      params = checkpointing.restore_params(ckpt_dir, step, vocab_hash=vocab.content_hash)
      return pl.policy_rollouts(model, params, table, scenes, a.num_rollouts, a.seed, a.batch, rollout_cfg=rcfg,
                                threads=a.threads)
    rows.append((f"step {step}", cached(os.path.join(a.out, f"step_{step}.json"), key, make)["buckets"]))
  print(f"{'run':18s}  " + "  ".join(ROWS))
  for name, b in rows:
    print(f"{name:18s}  " + "  ".join(f"{b[r]:{len(r)}.4f}" for r in ROWS))
  return 0


if __name__ == "__main__":
  run(main)
