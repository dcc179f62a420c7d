"""bin/dataset_stats: realism statistics of a WOMD-format dataset (synthetic or real).

  bin/dataset_stats GLOB_OR_DIR [--json OUT]

Prints per-type speed / acceleration / yaw-rate percentiles, the gap to the leader, collision,
off-road and red-light-running rates, agents per scenario and map-feature counts; --json also
writes them as one JSON object.
"""
from __future__ import annotations

import json
import os

from decompgail_jax.cli.common import make_parser, run


def main(argv) -> int:
  p = make_parser("dataset_stats", __doc__.split("\n")[0])
  p.add_argument("path", help="a directory of *.tfrecord* shards, a glob, or one file")
  p.add_argument("--json", default=None, help="write the statistics to this JSON file")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  a = p.parse_args(argv)
  from decompgail_jax.data.synthetic import stats

  st = stats.stats_for_paths(stats.resolve_paths(a.path), progress=not a.quiet)
  print(stats.format_summary(st))
  if a.json:
    d = os.path.dirname(os.path.abspath(a.json))
    if not os.path.isdir(d):
      raise FileNotFoundError(f"{a.json}: --json directory {d} does not exist")
    tmp = f"{a.json}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
      json.dump(st, f, indent=1)
    os.replace(tmp, a.json)
    print(f"stats written to {a.json}")
  return 0


if __name__ == "__main__":
  run(main)
