"""bin/make_synthetic: write a synthetic WOMD dataset (scenario_pb2.Scenario protos in TFRecord shards).

  bin/make_synthetic --output DIR --num-scenarios N --seed S [--shards K] [--split train|val|test]
                     [--workers W] [--stats] [--picture PNG]

Writes DIR/<split>.tfrecord-00000-of-0000K ... (WOMD naming), each shard atomically. The same
arguments give byte-identical files whatever --workers is. --stats then prints the dataset
statistics (as bin/dataset_stats) and writes them to DIR/<split>_stats.json; --picture draws the
first six scenarios (lanes, edges, crosswalks, signals by state, agent boxes with trails) to a PNG.
"""
from __future__ import annotations

import json
import os

from decompgail_jax.cli.common import make_parser, run


def main(argv) -> int:
  p = make_parser("make_synthetic", __doc__.split("\n")[0])
  p.add_argument("--output", required=True, help="output directory")
  p.add_argument("--num-scenarios", type=int, required=True)
  p.add_argument("--seed", type=int, required=True)
  p.add_argument("--shards", type=int, default=1)
  p.add_argument("--split", default="train", help="train, val or test (test keeps 11 steps)")
  p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
  p.add_argument("--max-tracks", type=int, default=128, help="keep at most this many tracks (nearest the SDC)")
  p.add_argument("--tiles", type=int, default=1,
                 help="independent worlds side by side per scenario (1-9; 3 with --max-tracks 64: WOMD's scene shape)")
  p.add_argument("--stats", action="store_true", help="compute and write dataset statistics afterwards")
  p.add_argument("--picture", default=None, help="draw the first six scenarios to this PNG")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  a = p.parse_args(argv)
  from decompgail_jax.data.synthetic import generate, stats

  paths = generate.write_dataset(a.output, a.num_scenarios, a.seed, shards=a.shards, split=a.split,
                                 workers=a.workers, progress=not a.quiet, max_tracks=a.max_tracks, tiles=a.tiles)
  print(f"wrote {a.num_scenarios} scenarios to {len(paths)} shard(s): {paths[0]}{' ...' if len(paths) > 1 else ''}")
  if a.stats:
    st = stats.stats_for_paths(paths, progress=not a.quiet)
    out = os.path.join(a.output, f"{a.split}_stats.json")
    tmp = f"{out}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
      json.dump(st, f, indent=1)
    os.replace(tmp, out)
    print(stats.format_summary(st))
    print(f"stats written to {out}")
  if a.picture:
    from decompgail_jax.data.scenario import read_scenarios
    from decompgail_jax.data.synthetic import render

    scs = [sc for _, sc in zip(range(6), (sc for _, sc in read_scenarios(paths[0])))]
    render.save_grid(scs, a.picture)
    print(f"picture written to {a.picture}")
  return 0


if __name__ == "__main__":
  run(main)
