"""bin/demo: the study on the embedded synthetic world, end to end (resumable: rerun to continue).

  bin/demo [--quick] [--seeds N] [key=value overrides of configs/demo.py]
  bin/demo --config configs/demo.py:smoke workdir=DIR data_root=DIR/syn cache_root=DIR/cache   # test sizes

1. generate the synthetic train / val / test splits (once, into data/synthetic/), preprocess them;
2. evaluate the baselines: log replay, the tokenized log (the log through the vocabulary: its
   ceiling), stand-still and constant velocity (JAX WOSAC 2025 metrics, 32 rollouts per scene);
3. take the shipped BC policy (`bc_init`, decompgail_jax/assets/bc_nano_synthetic) or, with
   --retrain-bc, BC-pretrain SMART-nano here; evaluate it;
4. fine-tune from that BC checkpoint with the configured methods (DecompGAIL; :long and :smoke also
   PS-GAIL with all and with 5 neighbours), N seeds each, evaluate each;
5. write runs/demo/report.md with the table, the stability figure and the reward / realism figures.
"""
from __future__ import annotations

import os
import time

from decompgail_jax.cli.common import make_parser, run


def main(argv) -> int:
  p = make_parser("demo", __doc__.splitlines()[0])
  p.add_argument("--quick", action="store_true", help="a first look at small sizes (about 4 minutes on 2 CPU cores with a cold XLA cache)")
  p.add_argument("--seeds", type=int, default=None, help="fine-tune seeds (mean and std in the report)")
  p.add_argument("--config", default="configs/demo.py", help="the demo config file")
  p.add_argument("--retrain-bc", action="store_true",
                 help="BC-pretrain the policy here (bc_* settings) instead of starting from the shipped one (bc_init)")
  p.add_argument("overrides", nargs="*", help="config overrides key=value")
  a = p.parse_args(argv)
  from decompgail_jax.configlib import load_config
  from decompgail_jax.errors import UserError

  cfg = load_config(f"{a.config}:quick" if a.quick else a.config, a.overrides)
  seeds = list(range(int(a.seeds if a.seeds is not None else cfg.num_seeds)))
  if not seeds:
    raise UserError("--seeds: must be >= 1")
  if a.quick or a.retrain_bc:
    cfg.unlock()
    if a.quick:
      cfg.workdir = cfg.workdir + "_quick"
    if a.retrain_bc:
      cfg.bc_init = ""
    cfg.lock()
  from decompgail_jax.train import workdir_lock
  # One bin/demo per workdir; its BC and fine-tunes lock their own subfolders on top.
  with workdir_lock.locked(cfg.workdir):
    return _run(argv, cfg, seeds)


def _run(argv, cfg, seeds) -> int:
  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.errors import UserError

  timings = {}
  t_all = time.time()

  def timed(name, fn, *args):
    t0 = time.time()
    out = fn(*args)
    timings[name] = timings.get(name, 0.0) + time.time() - t0
    return out

  paths = timed("synthetic data", pl.ensure_data, cfg)
  bc_cfg = pl.bc_config(cfg)
  caches = timed("preprocess", pl.ensure_caches, cfg, bc_cfg.data)
  # From here on the study runs one XLA program at a time; a background can compile the next ones.
  workers = int(cfg.compile_ahead)
  if workers < -1:
    raise UserError(f"compile_ahead={cfg.compile_ahead}: must be >= -1 (threads; 0 = off, -1 = auto)")
  if workers == -1:
    import jax
    workers = 0 if jax.default_backend() == "cpu" else 1
  if int(cfg.rollout_threads) < 1:
    raise UserError(f"rollout_threads={cfg.rollout_threads}: must be >= 1")
  ahead = pl.compile_ahead(cfg, bc_cfg, seeds[0], workers) if workers > 0 else None
  try:
    return _study(argv, cfg, bc_cfg, seeds, paths, caches, ahead, timings, timed, t_all)
  finally:
    if ahead is not None:
      ahead.close()


def _study(argv, cfg, bc_cfg, seeds, paths, caches, ahead, timings, timed, t_all) -> int:
  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.demo import report

  def wait(name):
    if ahead is not None:
      ahead.wait(name)

  scenes, ids = pl.load_eval_scenes(caches["val"], int(cfg.eval_scenes))
  eval_dir = os.path.join(cfg.workdir, "eval")

  def cached_eval(name, make_rollouts, source=None):
    # Reused only if it scored the same scenes, rollout count and training length (else stale).
    key = {"scenario_ids": list(ids), "num_rollouts": int(cfg.num_rollouts), "seed": int(cfg.seed), "source": source,
           "top_k": int(cfg.top_k)}
    return pl.cached_evaluate(scenes, ids, make_rollouts, os.path.join(eval_dir, f"{name}.json"), key)

  def vocab_table():
    from decompgail_jax.tokens import agent as agent_tok
    from decompgail_jax.train.smart_task import load_vocabulary
    return agent_tok.vocab_table(load_vocabulary(bc_cfg.tokens))

  baselines = {}
  for kind, label in pl.BASELINES:
    # The tokenized log depends on the vocabulary and the tokenizer: part of its cache key.
    source = None if kind != "tokenized_log" else {
        "vocab_path": str(bc_cfg.tokens.vocab_path), "vocab_size": int(bc_cfg.tokens.vocab_size),
        "heading_threshold": float(bc_cfg.tokens.heading_threshold)}
    make = lambda k=kind: pl.baseline_rollouts(scenes, k, int(cfg.num_rollouts),
                                               vocab_table() if k == "tokenized_log" else None,
                                               float(bc_cfg.tokens.heading_threshold))
    baselines[label] = timed("evaluate", cached_eval, kind, make, source)

  if cfg.bc_init:
    bc_dir, bc_source = pl.shipped_bc(cfg.bc_init, bc_cfg), {"bc_init": str(cfg.bc_init)}
  else:
    bc_dir, bc_source = timed("BC pretraining", pl.train_bc, cfg), {"bc_updates": int(cfg.bc_steps)}

  def policy_eval(name, params_fn, source):
    def make():
      from decompgail_jax.models.policy import SmartPolicy
      from decompgail_jax.models.presets import ModelConfig
      from decompgail_jax.tokens import agent as agent_tok
      from decompgail_jax.train.smart_task import load_vocabulary
      wait("policy rollouts")
      model = SmartPolicy(ModelConfig.from_config(bc_cfg.model))
      table = agent_tok.vocab_table(load_vocabulary(bc_cfg.tokens))
      from decompgail_jax.sim.config import RolloutConfig
      rcfg = RolloutConfig(num_rollouts=int(cfg.num_rollouts), top_k=int(cfg.top_k))
      return pl.policy_rollouts(model, params_fn(), table, scenes, int(cfg.num_rollouts), int(cfg.seed) + 17,
                                int(cfg.rollout_batch), rollout_cfg=rcfg, fast_compile=bool(cfg.fast_compile),
                                threads=int(cfg.rollout_threads))
    return timed("evaluate", cached_eval, name, make, source)

  def bc_params():
    from decompgail_jax.train import checkpointing
    return checkpointing.restore_params(bc_dir, "latest")

  bc_eval = policy_eval("bc", bc_params, bc_source)

  def fine_tune(name, spec, seed):
    wait(f"fine-tune {name}")
    return pl.train_gail(cfg, name, spec, seed, bc_dir)

  from decompgail_jax.viz.figures import read_jsonl
  runs, logs, seed_logs, last_dirs = {}, {}, {}, {}
  for name, spec in cfg.methods.items():
    runs[name], seed_logs[name] = [], []
    for seed in seeds:
      wd, params = timed(f"fine-tune {name}", fine_tune, name, spec, seed)
      last_dirs.setdefault(name, wd)
      seed_logs[name].append(read_jsonl(os.path.join(wd, "metrics.jsonl")))
      runs[name].append(policy_eval(f"{pl.run_slug(name)}_seed{seed}", lambda p=params: p,
                                    {**bc_source, "iterations": int(cfg.gail_iterations)}))
    logs[name] = seed_logs[name][0]  # the first seed's: the stability figure and the figures' run

  fig_dir = os.path.join(cfg.workdir, "figures")
  figures = {}
  from decompgail_jax.viz.figures import stability_figure
  figures["stability"] = timed("figures", stability_figure, logs, os.path.join(fig_dir, "stability.png"))
  if "DecompGAIL" in last_dirs:
    k = int(cfg.figure_scenes)
    npz = timed("figures", pl.ensure_score_rollouts, last_dirs["DecompGAIL"], scenes[:k], ids[:k], int(cfg.seed),
                os.path.join(fig_dir, "decompgail_scores.npz"),
                {**bc_source, "iterations": int(cfg.gail_iterations)})
    figures.update(timed("figures", pl.render_score_figures, npz, paths["val"], fig_dir))
  timings["total"] = time.time() - t_all
  timings = pl.stage_times(os.path.join(cfg.workdir, "stage_times.json"), timings)
  settings = {"argv": ["bin/demo"] + list(argv), "seeds": seeds, "validation scenes": len(ids),
              "rollouts per scene": int(cfg.num_rollouts), "BC": (f"shipped {cfg.bc_init}" if cfg.bc_init else f"{int(cfg.bc_steps)} updates here"),
              "fine-tune iterations": int(cfg.gail_iterations), "tracks per scene (max)": int(cfg.max_tracks)}
  out = report.write_report(os.path.join(cfg.workdir, "report.md"), baselines=baselines, bc=bc_eval, runs=runs,
                            logs=logs, seeds=seeds, figures=figures, timings=timings, settings=settings,
                            seed_logs=seed_logs)
  pl.log(f"report: {out} ({timings['total'][1]:.0f} s in this sitting)")
  with open(out) as f:
    text = f.read()
  start = text.find("## Realism")
  print(text[start:text.find("## Training stability")] if start >= 0 else text)
  return 0


if __name__ == "__main__":
  run(main)
