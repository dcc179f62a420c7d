"""bin/preprocess: WOMD scenario TFRecords -> the cache of fixed-shape scenes (ArrayRecord shards).

  bin/preprocess --input GLOB --output DIR [--workers N] [--split NAME] [--config FILE[:ARG]]
  bin/preprocess --config configs/data_womd.py:/data/womd/scenario --split validation --output cache/val

One output shard per input shard, resumable (finished shards are skipped), with DIR/manifest.json;
prints a dataset summary at the end. Without --input, the config's `inputs.SPLIT` folder is used.
One job per output folder (DIR/.lock: a second one is refused while the first runs).
"""
from __future__ import annotations

import glob
import os

from decompgail_jax.cli.common import make_parser, no_files_error, preset_graphs, run
from decompgail_jax.errors import UserError

SPLITS = ("training", "validation", "testing")


def check_input(inp: str) -> None:
  """A folder is read file by file, not recursively: one of folders only (or a glob of folders) gets
  the hint to name the files."""
  if os.path.isdir(inp):
    if not any(e.is_file() and not e.name.startswith(".") for e in os.scandir(inp)):
      raise UserError(f"--input {inp}: the folder has no files (only folders?); give the files, e.g. "
                      f"'{inp.rstrip('/')}/*/*.tfrecord*' (quoted)")
    return
  hits = glob.glob(os.path.expanduser(inp))
  if hits and all(os.path.isdir(h) for h in hits):
    raise no_files_error(inp, "input file")


def main(argv) -> int:
  p = make_parser("preprocess", __doc__.splitlines()[0])
  p.add_argument("--input", default=None, help="glob (quote it) or folder of WOMD scenario TFRecords")
  p.add_argument("--output", required=True, help="cache folder (created)")
  p.add_argument("--workers", type=int, default=max(1, min(8, os.cpu_count() or 1)), help="processes")
  p.add_argument("--split", default="training", help="training, validation or testing (recorded in the manifest)")
  p.add_argument("--config", default=None,
                 help="data config file[:arg], or a training config (its data section); default: the built-in defaults")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  args = p.parse_args(argv)
  if args.split not in SPLITS:
    raise UserError(f"--split {args.split!r}: expected one of {', '.join(SPLITS)}")
  if args.workers < 1:
    raise UserError(f"--workers {args.workers}: expected at least 1")

  from decompgail_jax.data import preprocess as pp
  from decompgail_jax.data.config import default_data_config

  if args.config:
    from decompgail_jax.configlib import load_config
    cfg = load_config(args.config)
    if "data" in cfg:  # a training config (configs/bc_shipped.py): the scenes as its model sees them
      cfg = cfg.data
  else:
    cfg = default_data_config()
  inp = args.input
  if inp is None:
    inp = cfg.get("inputs", {}).get(args.split, "") if "inputs" in cfg else ""
    if not inp:
      raise UserError(f"--input is missing and the config has no inputs.{args.split} folder")
  check_input(inp)
  pp.resolve_inputs(inp)  # no input: fail before the output folder (and its lock) exists
  if os.path.exists(args.output) and not os.path.isdir(args.output):
    raise UserError(f"--output {args.output}: is a file, not a cache folder")
  from decompgail_jax.train import workdir_lock
  with workdir_lock.locked(args.output):
    man = pp.preprocess(inp, args.output, cfg, workers=args.workers, split=args.split, progress=not args.quiet,
                        graphs=preset_graphs())
  print(pp.format_summary(man, args.output))
  return 0 if man["failed_shards"] == 0 else 1


if __name__ == "__main__":
  run(main)
