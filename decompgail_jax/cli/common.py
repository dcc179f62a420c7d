"""Shared CLI plumbing: one-line errors for user mistakes, `--debug` for tracebacks."""
from __future__ import annotations

import argparse
import os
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


def preset_graphs() -> dict:
  """The policy presets' neighbour graphs {preset: {graph: (radius, cap)}} for the statistics."""
  from decompgail_jax.data.neighbours import preset_graphs as graphs
  from decompgail_jax.models.presets import PRESETS
  return graphs(PRESETS)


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
