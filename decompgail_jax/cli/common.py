"""Shared CLI plumbing: one-line errors for user mistakes, `--debug` for tracebacks."""
from __future__ import annotations

import argparse
import glob
import os
import signal
import sys
import traceback
from typing import Callable, Sequence

from decompgail_jax.errors import UserError

# Errors that mean "bad input or a user mistake": reported as one line, never a traceback.
_USER_ERRORS = (UserError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog=prog, description=description)
  p.add_argument("--debug", action="store_true", help="show the full traceback on errors")
  return p


def training_parser(prog: str, description: str, config_help: str = "configs/FILE.py[:ARG]",
                    init_help: str | None = None) -> argparse.ArgumentParser:
  """The training commands' shared options: --config, [--init], --workdir, --allow-config-change, overrides."""
  p = make_parser(prog, description)
  p.add_argument("--config", required=True, help=config_help)
  if init_help is not None:
    p.add_argument("--init", default=None, help=init_help)
  if init_help is not None:
    p.add_argument("--model-from-init", action="store_true",
                   help="take the model architecture and the vocabulary from --init's checkpoint (e.g. a "
                        "bin/import_catk workdir); the config keeps its runtime model fields "
                        f"({', '.join(RUNTIME_MODEL_FIELDS)})")
  p.add_argument("--workdir", required=True, help="run directory (checkpoints, metrics.jsonl, tb/)")
  p.add_argument("--allow-config-change", action="store_true",
                 help="resume even though training settings (learning rate, steps, batch, ...) differ from the checkpoint's")
  p.add_argument("overrides", nargs="*", help="config overrides key=value")
  return p


RUNTIME_MODEL_FIELDS = ("dropout", "hist_drop_prob", "attention", "rel_table_points")  # not architecture


def model_from_checkpoint(config, checkpoint: str) -> None:
  """config.model (but RUNTIME_MODEL_FIELDS) and config.tokens from `checkpoint`'s stored config, in place."""
  import ml_collections

  from decompgail_jax.train import checkpointing
  stored = checkpointing.read_checkpoint_config(checkpoint)
  for section in ("model", "tokens"):
    if section not in stored:
      raise UserError(f"{checkpoint}: its config has no {section!r} section to take (--model-from-init)")
  keep = {k: config.model[k] for k in RUNTIME_MODEL_FIELDS if k in config.get("model", {})}
  config.model = ml_collections.ConfigDict({**stored["model"], **keep})
  config.tokens = ml_collections.ConfigDict(stored["tokens"])


def preset_graphs() -> dict:
  """The policy presets' neighbour graphs {preset: {graph: (radius, cap)}} for the statistics."""
  from decompgail_jax.data.neighbours import preset_graphs as graphs
  from decompgail_jax.models.presets import PRESETS
  return graphs(PRESETS)


def no_files_error(pattern: str, what: str = "file") -> Exception:
  """The one-line error for a path or glob that names no file; a folder gets the hint to use 'DIR/*'."""
  if os.path.isdir(pattern):
    d = pattern.rstrip("/") or "/"
    return UserError(f"{pattern}: is a folder, not a {what}; give its files, e.g. '{d}/*' (quoted)")
  hits = glob.glob(os.path.expanduser(pattern))
  if hits and all(os.path.isdir(h) for h in hits):
    return UserError(f"{pattern}: matches only folders, not a {what}; give their files, e.g. "
                     f"'{pattern.rstrip('/')}/*' (quoted)")
  return FileNotFoundError(f"{pattern}: no {what} matches")


def check_float_rollouts(rollouts, source: str, keys=("x", "y", "z", "heading")) -> None:
  """Coordinates stored as integers lost their fractions somewhere (a cast, a bad writer): refused,
  naming the file and the field, instead of being scored or submitted as if they were exact."""
  import numpy as np
  for k in keys:
    if k in rollouts and not np.issubdtype(np.asarray(rollouts[k]).dtype, np.floating):
      raise UserError(f"{source}: field {k} has dtype {np.asarray(rollouts[k]).dtype}, want floating-point "
                      "coordinates (metres / radians)")


def _stdout_reader_gone() -> bool:
  """Whether stdout is a pipe (or socket) whose reader has closed it (poll reports an error on it)."""
  try:
    import select
    poll = select.poll()
    poll.register(sys.stdout.fileno(), select.POLLOUT)
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))
  except (OSError, ValueError, AttributeError):
    return False


def _quiet_broken_pipe() -> None:
  # The reader went away (`| head -1`): stop quietly like a shell tool. Point stdout at /dev/null so
  # the interpreter's last flush of the buffered output cannot raise again.
  try:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
  except (OSError, ValueError):
    pass
  sys.exit(128 + signal.SIGPIPE)


def setup_logging() -> None:
  """INFO messages of the library on stderr; the chatty absl / jax / orbax loggers at WARNING."""
  import logging
  logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
  for noisy in ("absl", "jax", "orbax"):
    logging.getLogger(noisy).setLevel(logging.WARNING)


def run(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> None:
  """Runs `main(argv)`; user errors become `prog: error: <one line>` on stderr and exit code 2."""
  argv = list(sys.argv[1:] if argv is None else argv)
  debug = "--debug" in argv
  prog = os.environ.get("DECOMPGAIL_PROG") or sys.argv[0].rsplit("/", 1)[-1].removesuffix(".py")
  try:
    rc = main(argv)
    if sys.stdout is not None:
      sys.stdout.flush()  # output to a pipe is buffered: a reader that went away shows up here
  except BrokenPipeError:
    if not _stdout_reader_gone():
      raise  # another pipe (a worker's) broke: a real error, not `| head`
    _quiet_broken_pipe()
  except KeyboardInterrupt:
    print(f"{prog}: interrupted", file=sys.stderr)
    sys.exit(130)
  except _USER_ERRORS as e:
    if debug:
      traceback.print_exc()
    msg = " ".join(str(e).split()) or type(e).__name__
    print(f"{prog}: error: {msg}", file=sys.stderr)
    sys.exit(2)
  sys.exit(int(rc or 0))
