"""bin/train_clsft: CAT-K's closed-loop supervised fine-tuning of a BC policy, resuming from the workdir.

  bin/train_clsft --config configs/clsft.py[:ARG] --init BC_WORKDIR_OR_NAME --workdir DIR [key=value ...]

A BC run whose teacher-forced chain is the policy's own rollout, each decision the top-k token nearest
the log (`train.closed_loop_k`), with the recovery targets; sharded, checkpointed and resumed as
bin/train_bc. --init (a bin/train_bc workdir, a checkpoint folder or a shipped policy's name) sets
`train.init_checkpoint`; rerunning the same command resumes from the workdir's newest checkpoint.
"""
from __future__ import annotations

import os
from typing import Sequence

from decompgail_jax.cli.common import run, setup_logging, training_parser
from decompgail_jax.cli.train_bc import train
from decompgail_jax.errors import UserError


def main(argv: Sequence[str] | None) -> int:
  p = training_parser("train_clsft", "closed-loop SFT (CAT-K) of a BC policy", "configs/clsft.py[:ARG]",
                      "the BC policy to start from (default: the config's train.init_checkpoint)")
  args = p.parse_args(argv)
  setup_logging()

  from decompgail_jax.train import mesh as mesh_lib
  mesh_lib.maybe_initialize_distributed()
  from decompgail_jax.configlib import load_config

  config = load_config(args.config, args.overrides)
  if int(config.train.get("closed_loop_k", 0)) < 1:
    raise UserError(f"{args.config}: train.closed_loop_k={config.train.get('closed_loop_k', 0)}: closed-loop SFT "
                    "needs k >= 1 (configs/clsft.py sets 32; plain BC is bin/train_bc)")
  if args.init:
    config.train.init_checkpoint = args.init
  if args.model_from_init:
    if not config.train.get("init_checkpoint"):
      raise UserError("--model-from-init needs --init (or train.init_checkpoint)")
    from decompgail_jax.cli.common import model_from_checkpoint
    model_from_checkpoint(config, config.train.init_checkpoint)
  resuming = os.path.isdir(os.path.join(args.workdir, "checkpoints"))
  if not config.train.get("init_checkpoint") and not resuming:
    raise UserError(f"{args.workdir}: no checkpoint to resume and no policy to start from; pass --init BC_WORKDIR")
  return train(config, args.workdir, args.allow_config_change, "train_clsft")


if __name__ == "__main__":
  run(main)
