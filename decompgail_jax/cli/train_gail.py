"""bin/train_gail: DecompGAIL (or PS-GAIL) fine-tuning of a BC checkpoint, resuming from the workdir.

  bin/train_gail --config configs/decompgail.py[:ROOT,VARIANTS] --init BC_WORKDIR --workdir DIR [key=value ...]

`--init` is a bin/train_bc workdir (its `gail.init_step` checkpoint, "best" by default, is
restored); it is ignored when DIR already holds a GAIL checkpoint (the run resumes exactly).
Overrides address the config tree, e.g. `gail.num_iterations=500 gail.scene_realism=False`.
SIGTERM / SIGINT save a checkpoint and exit with 128 + signal. A resume under other training settings
than the checkpoint's is refused unless --allow-config-change.
"""
from __future__ import annotations

import sys
from typing import Sequence

from decompgail_jax.cli.common import run, setup_logging, training_parser


def main(argv: Sequence[str] | None) -> int:
  p = training_parser("train_gail", "GAIL fine-tuning (DecompGAIL / PS-GAIL) of a BC-pretrained policy",
                      init_help="BC workdir to start from (not needed to resume)")
  args = p.parse_args(argv)
  setup_logging()

  # The config first: a bad one is one error line, before the device log (loading it starts no backend).
  from decompgail_jax.configlib import load_config
  config = load_config(args.config, args.overrides)
  if args.model_from_init:
    if not args.init:
      from decompgail_jax.errors import UserError
      raise UserError("--model-from-init needs --init")
    from decompgail_jax.cli.common import model_from_checkpoint
    model_from_checkpoint(config, args.init)
  from decompgail_jax.train import mesh as mesh_lib
  mesh_lib.maybe_initialize_distributed()
  from decompgail_jax.train import gail

  result = gail.train_and_evaluate(config, args.workdir, init=args.init,
                                  allow_config_change=args.allow_config_change)
  m = result.last_metrics
  keys = ("disc/loss", "disc/policy_score_mean", "reward/mean", "bc/loss", "eval/metametric")
  summary = " ".join(f"{k}={m[k]:.4g}" for k in keys if k in m)
  print(f"train_gail: iteration {result.iteration}/{config.gail.num_iterations} {summary} "
        f"checkpoints={result.checkpoint_dir}", file=sys.stderr)
  return 0 if result.stopped_by is None else 128 + int(result.stopped_by)


if __name__ == "__main__":
  run(main)
