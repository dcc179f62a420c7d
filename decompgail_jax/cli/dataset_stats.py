"""bin/dataset_stats: realism statistics of a WOMD-format dataset (synthetic or real).

  bin/dataset_stats GLOB_OR_DIR [--json OUT] [--data-config FILE[:ARG]] [--neighbour-targets N]
                    [--neighbours-json OUT]

Prints per-type speed / acceleration / yaw-rate percentiles, the gap to the leader, collision,
off-road and red-light-running rates, agents per scenario and map-feature counts; --json also
writes them as one JSON object.

Then, per model preset (nano / mini / tiny) and graph (map_map, map_agent, agent_agent), the
sources within the graph's radius per target (p50 / p99 / max), the preset's cap K and how often
it binds (data/neighbours.py). These need the scenes as the model sees them: each scenario goes
through preprocess.build_scene at --data-config (default: WOMD's maxima, configs/data_womd.py,
whose 4096 map tokens / 128 agents fit real and synthetic scenarios alike; a scenario that does not
fit is counted, not used). --neighbour-targets N counts at most N evenly spaced targets per graph
and scene (default: all; ~0.5 s a 2400-token scene); --no-neighbours skips the section;
--neighbours-json writes it (table and histograms) as JSON (--json keeps the realism statistics only,
the object bin/make_synthetic --stats writes).
"""
from __future__ import annotations

import json
import os

from decompgail_jax.cli.common import make_parser, preset_graphs, run
from decompgail_jax.errors import UserError


def main(argv) -> int:
  p = make_parser("dataset_stats", __doc__.split("\n")[0])
  p.add_argument("path", help="a directory of *.tfrecord* shards, a glob, or one file")
  p.add_argument("--json", default=None, help="write the statistics to this JSON file")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  p.add_argument("--data-config", default=None,
                 help="data config FILE[:ARG] the scenes are built at (default: the WOMD maxima)")
  p.add_argument("--neighbour-targets", type=int, default=None,
                 help="sampled targets per graph and scene for the neighbour counts (default: all)")
  p.add_argument("--no-neighbours", action="store_true", help="skip the neighbour-cap section")
  p.add_argument("--neighbours-json", default=None, help="write the neighbour section to this JSON file")
  a = p.parse_args(argv)
  if a.neighbour_targets is not None and a.neighbour_targets < 1:
    raise UserError(f"--neighbour-targets {a.neighbour_targets}: expected at least 1")
  from decompgail_jax.data.synthetic import stats

  data_cfg = None
  if not a.no_neighbours:
    if a.data_config:
      from decompgail_jax.configlib import load_config
      data_cfg = load_config(a.data_config)
    else:
      from decompgail_jax.data.config import womd_data_config
      data_cfg = womd_data_config()
  st = stats.stats_for_paths(stats.resolve_paths(a.path), progress=not a.quiet, data_cfg=data_cfg,
                             neighbour_targets=a.neighbour_targets, graphs=preset_graphs())
  print(stats.format_summary(st))
  nb = st.pop("neighbours", None)
  if a.json:
    _write_json(a.json, st, "--json")
    print(f"stats written to {a.json}")
  if a.neighbours_json and nb is not None:
    _write_json(a.neighbours_json, nb, "--neighbours-json")
    print(f"neighbour counts written to {a.neighbours_json}")
  return 0


def _write_json(path: str, obj, flag: str) -> None:
  d = os.path.dirname(os.path.abspath(path))
  if not os.path.isdir(d):
    raise FileNotFoundError(f"{path}: {flag} directory {d} does not exist")
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1)
  os.replace(tmp, path)


if __name__ == "__main__":
  run(main)
