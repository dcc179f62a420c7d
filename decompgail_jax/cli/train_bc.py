"""bin/train_bc: behaviour-cloning pretraining (teacher forcing), resuming from the workdir.

  bin/train_bc --config configs/FILE.py[:ARG] --workdir DIR [key=value ...]

Overrides address the config tree, e.g. `train.num_steps=2000 train.global_batch=32`. Multi-process
jobs (JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or SLURM / Open MPI) are
initialised automatically; every process runs the same command. SIGTERM / SIGINT save a checkpoint
and exit with 128 + signal; rerunning the same command resumes (with other training settings only
under --allow-config-change).
"""
from __future__ import annotations

import sys
from typing import Sequence

from decompgail_jax.cli.common import run, setup_logging, training_parser


def main(argv: Sequence[str] | None) -> int:
  p = training_parser("train_bc", "BC pretraining of the motion-token policy")
  args = p.parse_args(argv)
  setup_logging()

  from decompgail_jax.train import mesh as mesh_lib
  mesh_lib.maybe_initialize_distributed()
  from decompgail_jax.configlib import load_config

  return train(load_config(args.config, args.overrides), args.workdir, args.allow_config_change, "train_bc")


def train(config, workdir: str, allow_config_change: bool, prog: str) -> int:
  """Runs `bc.train_and_evaluate` and prints its one-line summary; the exit status (128 + signal if stopped)."""
  from decompgail_jax.train import bc

  result = bc.train_and_evaluate(config, workdir, allow_config_change=allow_config_change)
  m = result.last_metrics
  summary = " ".join(f"{k}={m[k]:.4g}" for k in ("loss", "accuracy", "val_loss", "val_accuracy") if k in m)
  print(f"{prog}: update {result.update}/{config.train.num_steps} {summary} best_step={result.best_step} "
        f"checkpoints={result.checkpoint_dir}", file=sys.stderr)
  return 0 if result.stopped_by is None else 128 + int(result.stopped_by)


if __name__ == "__main__":
  run(main)
