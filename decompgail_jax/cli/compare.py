"""bin/compare: the metrics of several evaluation JSONs side by side, as the paper's Table 2 (markdown).

  bin/compare runs/bc/eval.json runs/decompgail/eval.json [--names BC,DecompGAIL] [--markdown OUT.md]

One row per run (meta-metric, kinematic, interactive, map-based, collision and offroad likelihood,
minADE); `--transpose` puts the runs in columns instead. Missing fields show as "–".
"""
from __future__ import annotations

import os

from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.errors import UserError


def build_parser():
  p = make_parser("compare", __doc__.splitlines()[0])
  p.add_argument("runs", nargs="+", help="evaluation JSON files")
  p.add_argument("--names", default=None, help="comma-separated run names (default: the file stems)")
  p.add_argument("--markdown", default=None, help="also write the table to this markdown file")
  p.add_argument("--digits", type=int, default=4, help="decimals shown")
  p.add_argument("--transpose", action="store_true", help="one column per run instead of one row")
  return p


def main(argv) -> int:
  args = build_parser().parse_args(argv)
  from decompgail_jax.viz import tables

  if args.names is not None:
    names = [n.strip() for n in args.names.split(",")]
    if len(names) != len(args.runs):
      raise UserError(f"--names gives {len(names)} names for {len(args.runs)} runs")
  else:
    names = tables.run_names(args.runs)
  if not 0 <= args.digits <= 10:
    raise UserError(f"--digits {args.digits}: expected 0..10")
  rows = [tables.table_row(tables.load_eval(p)) for p in args.runs]
  text = tables.markdown_table(names, rows, digits=args.digits, transpose=args.transpose)
  print(text, end="")
  if args.markdown:
    out = os.path.abspath(args.markdown)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
      f.write(text)
    os.replace(tmp, out)
  return 0


if __name__ == "__main__":
  run(main)
