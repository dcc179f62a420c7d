"""bin/rollout: closed-loop rollouts of raw WOMD scenarios -> the rollout `.npz` or a WOSAC submission.

  bin/rollout (--checkpoint DIR [--step latest|best|N] | --config FILE[:ARG] --random-init [--set K=V ...])
      --scenarios GLOB [GLOB ...] --output FILE [--num-rollouts 32] [--batch-size B] [--seed S]
      [--top-k 48] [--temperature 1.0] [--distribution top_k|full] [--log-replay]
      [--metadata configs/submission.py] [--meta K=V ...] [--agent-buckets 32,64,128] [--threads T]

Reads the TFRecords, preprocesses every scenario on the fly (`scene_from_scenario` with the
config's `data` settings), rolls every sim agent (each track valid at the current step) out with
the policy (`decompgail_jax.sim.rollout`, one jitted call per batch, scenes sharded over all
devices, batches driven by `sim.driver.rollout_scenes`), and writes OUTPUT: `.npz` (x, y, z, heading [S, R, A, 80], object_id [S, A],
scenario_id [S]) or, for `.binproto` / `.tar.gz`, a WOSAC submission (needs 32 rollouts; metadata
from --metadata, the parameter count from the params). Scene s uses the key fold_in(key(seed),
s), s its position in the input order, so the output does not depend on --batch-size or --threads.
Batches are cut to the smallest agent bucket that holds their agents (one compilation per bucket).
--threads batches run at once (default 2 on CPU, where one XLA program leaves the cores part idle:
two take 0.7-0.9 of the time, the gain largest for small scenes, `bin/benchmark rollout --threads
1,2`; 1 on accelerators); the next batch is read and preprocessed meanwhile, and a bucket's first batch
(its compile) runs alone.
"""
from __future__ import annotations

import os
import sys

from tqdm import tqdm

from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.cli.export_submission import DEFAULT_CONFIG as DEFAULT_METADATA, scenario_files
from decompgail_jax.errors import UserError
from decompgail_jax.xla_options import rollout_compiler_options


def _parse(argv):
  p = make_parser("rollout", __doc__.splitlines()[0])
  src = p.add_mutually_exclusive_group(required=True)
  src.add_argument("--checkpoint", help="training workdir, its checkpoints/ folder or one step folder")
  src.add_argument("--config", help="config FILE.py[:ARG] with model / tokens / data sections (with --random-init)")
  p.add_argument("--step", default="latest", help="checkpoint step: latest (default), best or an integer")
  p.add_argument("--random-init", action="store_true", help="random params (with --config): smoke tests, timing")
  p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of --config fields")
  p.add_argument("--scenarios", required=True, nargs="+", help="WOMD scenario TFRecord files or globs")
  p.add_argument("--output", required=True, help="OUT.npz, or OUT.binproto / OUT.tar.gz for a submission")
  p.add_argument("--num-rollouts", type=int, default=32)
  p.add_argument("--batch-size", type=int, default=0, help="scenes per jitted call (default: the device count)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--threads", type=int, default=0,
                 help="batches in flight at once (default: 2 on CPU, 1 on accelerators; the output is the same)")
  p.add_argument("--top-k", type=int, default=None, help="default: the config's rollout.top_k, else 48")
  p.add_argument("--temperature", type=float, default=None)
  p.add_argument("--distribution", choices=("top_k", "full"), default=None)
  p.add_argument("--log-replay", action="store_true", help="feed the tokenized log instead of samples")
  p.add_argument("--agent-buckets", default="32,64,128", help="agent-axis sizes to cut batches to ('' = none)")
  p.add_argument("--metadata", default=DEFAULT_METADATA, help="submission metadata config (for .binproto/.tar.gz)")
  p.add_argument("--meta", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of --metadata fields")
  p.add_argument("--fast-compile", action="store_true", help="XLA optimisation level 0: quicker compiles, slower "
                 "runs (tests and smoke runs)")
  p.add_argument("--no-progress", action="store_true")
  return p.parse_args(argv)


def _load_policy(args):
  """(config, model, params, vocab table, vocab) from --checkpoint or --config --random-init."""
  import jax.numpy as jnp
  import ml_collections

  from decompgail_jax.configlib import load_config
  from decompgail_jax.data import scene as scene_lib
  from decompgail_jax.models.policy import SmartPolicy, init_params
  from decompgail_jax.models.presets import ModelConfig
  from decompgail_jax.tokens import agent as agent_tok
  from decompgail_jax.train import checkpointing
  from decompgail_jax.train.smart_task import load_vocabulary

  if args.checkpoint:
    if args.random_init or args.set:
      raise UserError("--random-init and --set go with --config, not --checkpoint")
    config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(args.checkpoint, _step(args.step)))
  else:
    if not args.random_init:
      raise UserError("--config needs --random-init (to roll out trained params, give --checkpoint DIR)")
    config = load_config(args.config, args.set)
  for section in ("model", "tokens", "data"):
    if section not in config:
      raise UserError(f"{args.checkpoint or args.config}: config has no '{section}' section")
  vocab = load_vocabulary(config.tokens)
  try:
    mcfg = ModelConfig.from_config(config.model)
  except (TypeError, ValueError) as e:
    raise UserError(f"{args.checkpoint or args.config}: model config: {e}") from None
  if mcfg.vocab_size != vocab.size:
    raise UserError(f"config: model.vocab_size={mcfg.vocab_size} but the vocabulary has {vocab.size} tokens")
  model = SmartPolicy(mcfg)
  table = agent_tok.vocab_table(vocab)
  if args.checkpoint:
    params = checkpointing.restore_params(args.checkpoint, _step(args.step), vocab_hash=vocab.content_hash)
  else:
    # A small zero scene: the parameters depend only on the key, and the init compiles quicker.
    shapes = scene_lib.scene_shapes(8, 16, 4, 4, 2, int(config.data.num_steps))
    scene = scene_lib.Scene.from_dict({k: jnp.zeros(s, dt) for k, (s, dt) in shapes.items()})
    params = init_params(model, table, args.seed, scene)
  return config, model, params, table


def _step(step):
  if step in (None, "latest", "best"):
    return step
  try:
    return int(step)
  except ValueError:
    raise UserError(f"--step: {step!r} is not latest, best or an integer") from None


def _rollout_cfg(args, config):
  from decompgail_jax.sim.config import RolloutConfig, rollout_config

  base = rollout_config()
  if "rollout" in config:
    base.update(dict(config.rollout))
  over = {"num_rollouts": args.num_rollouts, "teacher_forced": bool(args.log_replay) or bool(base.teacher_forced),
          "heading_threshold": float(config.tokens.get("heading_threshold", base.heading_threshold))}
  for name in ("top_k", "temperature", "distribution"):
    if getattr(args, name) is not None:
      over[name] = getattr(args, name)
  try:
    return RolloutConfig.from_config(base, **over)
  except ValueError as e:
    raise UserError(f"rollout settings: {e}") from None


def _buckets(text: str, max_agents: int) -> list[int]:
  try:
    b = sorted({int(x) for x in text.split(",") if x.strip()})
  except ValueError:
    raise UserError(f"--agent-buckets: {text!r} is not a comma-separated list of integers") from None
  if any(x < 1 for x in b):
    raise UserError(f"--agent-buckets: sizes must be >= 1, got {text!r}")
  return [x for x in b if x < max_agents] + [max_agents]


def _metadata(args, params):
  from decompgail_jax import submission
  from decompgail_jax.configlib import load_config
  from decompgail_jax.train.checkpointing import count_params

  md = dict(load_config(args.metadata, args.meta))
  md.pop("scenarios_per_shard", None)
  md["num_model_parameters"] = submission.format_num_params(count_params(params))
  submission.check_metadata(md, source=args.metadata)  # before the (long) rollouts, not after
  return md


def main(argv) -> int:
  args = _parse(argv)
  out_path = args.output
  want_sub = out_path.endswith((".binproto", ".tar.gz"))
  if not want_sub and not out_path.endswith(".npz"):
    raise UserError(f"--output: {out_path!r} must end in .npz, .binproto or .tar.gz")
  parent = os.path.dirname(os.path.abspath(out_path))
  if not os.path.isdir(parent):
    raise FileNotFoundError(f"{out_path}: directory {parent} does not exist")
  if args.num_rollouts < 1:
    raise UserError(f"--num-rollouts: must be >= 1, got {args.num_rollouts}")
  if want_sub and args.num_rollouts != 32:
    raise UserError(f"--num-rollouts: a WOSAC submission needs exactly 32 rollouts, got {args.num_rollouts}")
  if args.batch_size < 0:
    raise UserError(f"--batch-size: must be >= 1, got {args.batch_size}")
  if args.threads < 0:
    raise UserError(f"--threads: must be >= 1 (0: the default), got {args.threads}")

  import jax

  from decompgail_jax import submission
  from decompgail_jax.data.loader import data_mesh
  from decompgail_jax.data.preprocess import count_records, scene_from_scenario
  from decompgail_jax.data.scenario import read_scenarios
  from decompgail_jax.sim.driver import rollout_scenes
  from decompgail_jax.sim.output import concat_arrays, scene_arrays
  from decompgail_jax.sim.rollout import make_rollout_fn

  files = scenario_files(args.scenarios)
  config, model, params, table = _load_policy(args)
  rcfg = _rollout_cfg(args, config)
  md = _metadata(args, params) if want_sub else None
  n_dev = jax.device_count()
  batch = args.batch_size or n_dev
  batch = -(-batch // n_dev) * n_dev  # a multiple of the device count
  mesh = data_mesh()
  run_fn = make_rollout_fn(model, rcfg, mesh, rollout_compiler_options(args.fast_compile))
  buckets = _buckets(args.agent_buckets, int(config.data.max_agents))
  params = jax.device_put(params, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
  threads = args.threads or (2 if jax.default_backend() == "cpu" else 1)
  sim_ids = {}

  def scenes():
    index = 0
    for path in files:
      for rec, sc in read_scenarios(path):
        if sc.scenario_id in sim_ids:
          raise UserError(f"{path} record {rec}: scenario {sc.scenario_id} appears twice in the scenario files")
        scene = scene_from_scenario(sc, config.data, index)
        sim_ids[sc.scenario_id] = submission.sim_agent_ids_of(sc)
        yield scene, sc.scenario_id
        index += 1

  total = sum(count_records(f) for f in files)
  bar = tqdm(total=total, desc="rollout", unit="scenario", disable=args.no_progress, file=sys.stderr)
  # The program's in_shardings place each numpy batch (mesh=None here); a bucket's first batch compiles alone.
  parts = list(rollout_scenes(run_fn, params, table, scenes(), batch, jax.random.key(args.seed), buckets=buckets,
                              threads=threads, compile_alone=True, convert=scene_arrays, progress=bar.update))
  bar.close()
  if not parts:
    raise UserError(f"{args.scenarios[0]}: no scenarios found")
  rollouts = concat_arrays(parts)
  submission.validate_rollouts(rollouts, sim_ids, n_rollouts=rcfg.num_rollouts, where=out_path)
  if want_sub:
    submission.write_submission(rollouts, md, out_path, progress=not args.no_progress)
  else:
    submission.save_rollouts_npz(out_path, rollouts)
  print(f"rollout: {len(sim_ids)} scenarios x {rcfg.num_rollouts} rollouts -> {out_path}", file=sys.stderr)
  return 0


if __name__ == "__main__":
  run(main)
