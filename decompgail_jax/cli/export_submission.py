"""bin/export_submission: rollouts -> a WOSAC sim-agents submission (`.tar.gz` of binproto shards).

  bin/export_submission --rollouts FILE.npz --scenarios GLOB [GLOB ...] --output OUT.tar.gz
      [--config configs/submission.py] [--set KEY=VALUE ...] (--checkpoint DIR [--step latest|best|N] | --num-params N)
      [--scenarios-per-shard K] [--partial]

The sim agents of every scenario (tracks valid at current_time_index) come from the scenario files;
every scenario must have rollouts of exactly those agents (32 rollouts of 80 finite steps), checked
before anything is written (`--partial` allows scenarios of the files to be left out, for local
tests only: the leaderboard wants the whole test split). The metadata comes from the config; the
parameter count is counted from the checkpoint's params or given as --num-params. OUT ending in
`.tar.gz` gets the tarball with bare member names, `.binproto` one file (or its shards), anything
else is a directory of `submission.binproto-NNNNN-of-NNNNN` shards.
"""
from __future__ import annotations

import glob
import os
import re

from tqdm import tqdm

from decompgail_jax import submission
from decompgail_jax.cli.common import check_float_rollouts, make_parser, no_files_error, run
from decompgail_jax.configlib import load_config
from decompgail_jax.data.scenario import read_scenarios
from decompgail_jax.errors import UserError

DEFAULT_CONFIG = "configs/submission.py"  # from any working directory: load_config finds it (configlib.config_file)


def scenario_files(patterns) -> list[str]:
  files = []
  for pat in patterns:
    hits = sorted(glob.glob(pat)) if any(c in pat for c in "*?[") else [pat]
    if not hits:
      raise FileNotFoundError(f"{pat}: no scenario file matches")
    for h in hits:
      if os.path.isdir(h):
        raise no_files_error(h, "scenario file")
      if not os.path.isfile(h):
        raise FileNotFoundError(f"{h}: no such scenario file")
    files += hits
  return list(dict.fromkeys(files))


def sim_agents_from_files(files, progress: bool = True) -> dict:
  """scenario_id -> int64 sim-agent ids, over every scenario of the files (duplicates are an error)."""
  out = {}
  bar = tqdm(desc="scenarios", unit="scenario", disable=not progress, leave=False)
  for path in files:
    for idx, sc in read_scenarios(path):
      if sc.scenario_id in out:
        raise UserError(f"{path} record {idx}: scenario {sc.scenario_id} appears twice in the scenario files")
      out[sc.scenario_id] = submission.sim_agent_ids_of(sc)
      bar.update(1)
  bar.close()
  return out


def num_params_from(args) -> str:
  if (args.checkpoint is None) == (args.num_params is None):
    raise UserError("give exactly one of --checkpoint DIR or --num-params N (the parameter count is required)")
  if args.num_params is not None:
    v = args.num_params.strip()
    if re.fullmatch(r"\d+", v):
      return submission.format_num_params(int(v))
    if re.fullmatch(r"\d+[KMB]", v):
      return v
    raise UserError(f"--num-params: {args.num_params!r} is not an integer (or an integer plus K/M/B)")
  from decompgail_jax.train import checkpointing  # imports JAX and Orbax: only on this path

  step = args.step if args.step in (None, "latest", "best") else int(args.step)
  params = checkpointing.restore_params(args.checkpoint, step)
  return submission.format_num_params(checkpointing.count_params(params))


def main(argv) -> int:
  p = make_parser("export_submission", __doc__.splitlines()[0])
  p.add_argument("--rollouts", required=True, help="rollouts .npz (project layout) or an existing submission")
  p.add_argument("--scenarios", required=True, nargs="+", help="scenario TFRecord files or globs")
  p.add_argument("--output", required=True, help="OUT.tar.gz (or .binproto, or a directory)")
  p.add_argument("--config", default=DEFAULT_CONFIG, help="metadata config file[:arg]")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
  p.add_argument("--checkpoint", help="checkpoint (workdir, checkpoints/ or a step dir) to count params from")
  p.add_argument("--step", default=None, help="checkpoint step: latest (default), best or a number")
  p.add_argument("--num-params", default=None, help="the model's parameter count (instead of --checkpoint)")
  p.add_argument("--scenarios-per-shard", type=int, default=None)
  p.add_argument("--partial", action="store_true", help="allow scenarios of the files without rollouts")
  p.add_argument("--no-progress", action="store_true")
  args = p.parse_args(argv)
  progress = not args.no_progress

  cfg = load_config(args.config, args.set)
  meta = {k: cfg[k] for k in submission.METADATA_FIELDS if k in cfg and k != "num_model_parameters"}
  extra = sorted(set(cfg.keys()) - set(submission.METADATA_FIELDS) - {"scenarios_per_shard"})
  if extra:
    raise UserError(f"{args.config}: unknown submission field {extra[0]}")
  per_shard = args.scenarios_per_shard or int(cfg.get("scenarios_per_shard", 100))
  if args.rollouts.endswith(".npz"):
    rollouts = submission.load_rollouts_npz(args.rollouts)
  else:
    rollouts = submission.read_submission(args.rollouts)
  check_float_rollouts(rollouts, args.rollouts)
  meta["num_model_parameters"] = num_params_from(args)
  submission.check_metadata(meta, source=args.config.partition(':')[0])  # metadata errors before the slow scenario scan
  sim_ids = sim_agents_from_files(scenario_files(args.scenarios), progress)
  submission.validate_rollouts(rollouts, sim_ids, require_all=not args.partial, where=args.rollouts)
  written = submission.write_submission(rollouts, meta, args.output, scenarios_per_shard=per_shard,
                                        progress=progress)
  n = int(rollouts["x"].shape[0])
  shards = -(-n // per_shard)
  size = sum(os.path.getsize(w) for w in written)
  print(f"wrote {n} scenarios in {shards} shard(s), {size} bytes, num_model_parameters="
        f"{meta['num_model_parameters']}: {', '.join(written)}")
  return 0


if __name__ == "__main__":
  run(main)
