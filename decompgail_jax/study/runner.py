"""bin/study's runs: the plan, one fine-tune and its evaluation at a time, and what each finished run leaves.

  plan(cfg)            -> [Run]: every (method, seed) of configs/study.py, in the order they run
  run_all(cfg, ...)    runs the plan's unfinished runs, an interrupted one first (each resumes from its
                       checkpoints: bin/train_gail or bin/train_clsft underneath)

A finished run leaves OUT/runs/<slug>/ (committed): metrics.jsonl (the fine-tune's log: discriminator
scores every iteration, the meta-metric and collisions every `gail_eval_every`), eval.json (32
validation scenes x 32 rollouts) and run.json (method, seed, spec, iterations, seconds, commit). A run
whose run.json exists is done; the report (`study.report`) reads nothing else. BC and the baselines
are scored once per evaluation seed into OUT/runs/bc/ and OUT/baselines/.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import time
from typing import Callable, Sequence

import ml_collections

from decompgail_jax.demo import pipeline as pl
from decompgail_jax.errors import UserError


@dataclasses.dataclass(frozen=True)
class Run:
  method: str
  seed: int
  spec: str
  ablation: bool

  @property
  def slug(self) -> str:
    return f"{pl.run_slug(self.method)}_seed{self.seed}"


def plan(cfg: ml_collections.ConfigDict) -> list[Run]:
  """Every main method seed by seed (the paper's claims need their seeds first), then the ablations."""
  unknown = [m for m in list(cfg.main_methods) + list(cfg.ablations) if m not in cfg.methods]
  if unknown:
    raise UserError(f"study config: {unknown} in main_methods / ablations but not in methods")
  named = list(cfg.get("clsft_methods", [])) + [m for pair in cfg.get("init_from", {}).items() for m in pair]
  if unknown := [m for m in named if m not in cfg.methods]:
    raise UserError(f"study config: {unknown} in clsft_methods / init_from but not in methods")
  seeds = [int(s) for s in cfg.main_seeds]
  if not seeds:
    raise UserError("study config: main_seeds is empty")
  runs = [Run(m, s, cfg.methods[m], False) for s in seeds for m in cfg.main_methods]
  runs += [Run(m, int(s), cfg.methods[m], True) for s in cfg.ablation_seeds for m in cfg.ablations]
  return runs


def run_dir(cfg, name: str) -> str:
  return os.path.join(cfg.out_dir, "runs", name)


def is_done(cfg, run: Run) -> bool:
  return os.path.isfile(os.path.join(run_dir(cfg, run.slug), "run.json"))


def interrupted(cfg, run: Run) -> bool:
  """Started and not finished: its workdir has checkpoints (run_all resumes it first)."""
  return not is_done(cfg, run) and os.path.isdir(os.path.join(pl.run_workdir(cfg, run.method, run.seed), "checkpoints"))


def git_commit(cfg, paths: list[str], message: str) -> None:
  """`git add` + `git commit` of `paths` (the repository holding out_dir); a failure is one line."""
  root = subprocess.run(["git", "-C", os.path.abspath(cfg.out_dir), "rev-parse", "--show-toplevel"],
                        capture_output=True, text=True)
  if root.returncode:
    raise UserError(f"--commit: {cfg.out_dir} is not inside a git repository ({root.stderr.strip()})")
  top = root.stdout.strip()
  rel = [os.path.relpath(os.path.abspath(p), top) for p in paths]
  def git(*cmd):
    return subprocess.run(["git", "-C", top, *cmd], capture_output=True, text=True)
  for cmd in (["add", "--", *rel], ["commit", "-q", "-m", message, "--", *rel]):
    if cmd[0] == "commit" and git("diff", "--cached", "--quiet", "--", *rel).returncode == 0:
      return  # nothing new under these paths (e.g. the report was committed with the run)
    r = git(*cmd)
    if r.returncode:
      raise UserError(f"--commit: git {cmd[0]} failed: {(r.stderr or r.stdout).strip().splitlines()[-1]}")


def code_commit() -> str:
  r = subprocess.run(["git", "-C", os.path.dirname(os.path.abspath(__file__)), "rev-parse", "--short", "HEAD"],
                     capture_output=True, text=True)
  return r.stdout.strip() if r.returncode == 0 else "unknown"


class Study:
  """The study's shared state: data, caches, the evaluation scenes, the BC checkpoint, compiled rollouts."""

  def __init__(self, cfg: ml_collections.ConfigDict):
    self.cfg = cfg
    self.paths = pl.ensure_data(cfg)
    self.bc_cfg = pl.bc_config(cfg)
    self.caches = pl.ensure_caches(cfg, self.bc_cfg.data)
    self.scenes, self.ids = pl.load_eval_scenes(self.caches["val"], int(cfg.eval_scenes))
    self.bc_dir = pl.shipped_bc(cfg.bc_init, self.bc_cfg) if cfg.bc_init else pl.train_bc(cfg)
    self._model = self._table = None

  def _policy(self):
    if self._model is None:
      from decompgail_jax.models.policy import SmartPolicy
      from decompgail_jax.models.presets import ModelConfig
      from decompgail_jax.tokens import agent as agent_tok
      from decompgail_jax.train.smart_task import load_vocabulary
      self._model = SmartPolicy(ModelConfig.from_config(self.bc_cfg.model))
      self._table = agent_tok.vocab_table(load_vocabulary(self.bc_cfg.tokens))
    return self._model, self._table

  def key(self, seed: int, source) -> dict:
    """What an evaluation scored: reused only when all of it matches."""
    c = self.cfg
    return {"scenario_ids": list(self.ids), "num_rollouts": int(c.num_rollouts), "top_k": int(c.top_k),
            "seed": int(seed), "source": source}

  def evaluate_policy(self, params, path: str, seed: int, source) -> dict:
    from decompgail_jax.sim.config import RolloutConfig
    c = self.cfg

    def make():
      model, table = self._policy()
      rcfg = RolloutConfig(num_rollouts=int(c.num_rollouts), top_k=int(c.top_k))
      return pl.policy_rollouts(model, params, table, self.scenes, int(c.num_rollouts), int(seed),
                                int(c.rollout_batch), rollout_cfg=rcfg, fast_compile=bool(c.fast_compile),
                                threads=int(c.rollout_threads))
    return pl.cached_evaluate(self.scenes, self.ids, make, path, self.key(seed, source))

  def baselines(self) -> None:
    """OUT/baselines/<kind>.json (deterministic: one evaluation each) and OUT/runs/bc/eval_seed<s>.json."""
    c = self.cfg
    _, table = self._policy()
    for kind, _ in pl.BASELINES:
      make = lambda k=kind: pl.baseline_rollouts(self.scenes, k, int(c.num_rollouts),
                                                 table if k == "tokenized_log" else None,
                                                 float(self.bc_cfg.tokens.heading_threshold))
      pl.cached_evaluate(self.scenes, self.ids, make, os.path.join(c.out_dir, "baselines", f"{kind}.json"),
                         self.key(0, {"baseline": kind}))
    from decompgail_jax.train import checkpointing
    params = None
    for s in c.eval_seeds:
      path = os.path.join(run_dir(c, "bc"), f"eval_seed{int(s)}.json")
      params = params if params is not None else checkpointing.restore_params(self.bc_dir, "latest")
      self.evaluate_policy(params, path, int(s), {"bc": str(c.bc_init or self.bc_dir)})

  def figures(self, workdir: str) -> list[str]:
    """OUT/figures/{reward,realism}.png: one rollout per scene coloured by the decomposed discriminator."""
    c = self.cfg
    k = int(c.figure_scenes)
    npz = pl.ensure_score_rollouts(workdir, self.scenes[:k], self.ids[:k], int(c.seed),
                                   os.path.join(workdir, "scores.npz"), {"iterations": int(c.gail_iterations)})
    return list(pl.render_score_figures(npz, self.paths["val"], os.path.join(c.out_dir, "figures")).values())

  def train(self, method: str, seed: int) -> tuple[str, object]:
    """(workdir, final params) of one method's run, trained or resumed: CAT-K's closed-loop SFT for the
    `clsft_methods`, else a GAIL fine-tune; from the shipped BC, or for an `init_from` method from the
    last checkpoint of its source's run with the same seed (trained first if its workdir is gone)."""
    c = self.cfg
    spec, init, extra = c.methods[method], self.bc_dir, []
    if method in c.get("init_from", {}):
      source = c.init_from[method]
      if source in c.get("init_from", {}):
        raise UserError(f"study config: init_from chains {method!r} -> {source!r} -> ...: one level only")
      init, _ = self.train(source, seed)
      extra = ["gail.init_step=latest"]  # the source's final policy, the one its row evaluates
    if pl.is_clsft(c, method):
      return pl.train_clsft(c, method, spec, seed, init)
    return pl.train_gail(c, method, spec, seed, init, extra)

  def fine_tune(self, run: Run, argv: list[str]) -> list[str]:
    """Trains (or resumes) and evaluates one run; writes OUT/runs/<slug>/ (and, for the first DecompGAIL
    run, the reward figures); returns what it wrote."""
    c = self.cfg
    t0 = time.time()
    workdir, params = self.train(run.method, run.seed)
    train_s = time.time() - t0
    clsft = pl.is_clsft(c, run.method)
    out = run_dir(c, run.slug)
    os.makedirs(out, exist_ok=True)
    shutil.copyfile(os.path.join(workdir, "metrics.jsonl"), os.path.join(out, "metrics.jsonl.tmp"))
    os.replace(os.path.join(out, "metrics.jsonl.tmp"), os.path.join(out, "metrics.jsonl"))
    t1 = time.time()
    self.evaluate_policy(params, os.path.join(out, "eval.json"), int(c.eval_seeds[0]),
                         {"run": run.slug, "iterations": int(c.clsft_steps if clsft else c.gail_iterations)})
    written = [out]
    if run.method == "DecompGAIL" and run.seed == int(c.main_seeds[0]) and int(c.figure_scenes) > 0:
      written += self.figures(workdir)
    pl._write_json(os.path.join(out, "run.json"), {
        "method": run.method, "seed": run.seed, "spec": run.spec, "ablation": run.ablation,
        **({"updates": int(c.clsft_steps), "overrides": list(c.clsft_overrides)} if clsft else
           {"iterations": int(c.gail_iterations), "gail_batch": int(c.gail_batch), "overrides": list(c.gail_overrides)}),
        "bc_init": str(c.bc_init), "init_from": str(c.get("init_from", {}).get(run.method, "bc")),
        "train_s": round(train_s, 1), "eval_s": round(time.time() - t1, 1),
        "code_commit": code_commit(), "command": " ".join(["bin/study", *argv]), "workdir": workdir})
    return written


def run_all(cfg: ml_collections.ConfigDict, argv: list[str], commit: bool = False, max_runs: int = -1,
            after_run: Callable[[list[str]], None] | None = None, only: Sequence[str] = ()) -> list[Run]:
  """Runs the unfinished runs of the plan in order (at most `max_runs`; < 0: all; with `only`, just
  those methods' runs, the plan and its report unchanged); after each one `after_run(paths written)`
  (the report) and, with `commit`, a git commit of those paths."""
  runs = plan(cfg)
  methods = {r.method for r in runs}
  if unknown := [m for m in only if m not in methods]:
    raise UserError(f"study: --only {unknown}: not a method of the plan (choose from {sorted(methods)})")
  unfinished = [r for r in runs if not is_done(cfg, r)]
  todo = [r for r in unfinished if not only or r.method in only]
  # an interrupted run (its checkpoints exist) resumes before any new one starts
  todo.sort(key=lambda r: not interrupted(cfg, r))
  pl.log(f"study: {len(runs) - len(unfinished)} of {len(runs)} runs done; {len(todo)} to go")
  if not todo:
    return []
  study = Study(cfg)
  study.baselines()
  if commit:
    git_commit(cfg, [os.path.join(cfg.out_dir, "baselines"), run_dir(cfg, "bc")], "study: baselines and BC evaluated")
  done = []
  for run in todo[:max_runs] if max_runs >= 0 else todo:
    pl.log(f"study: {run.method} seed {run.seed} ({run.spec})")
    written = study.fine_tune(run, argv)
    done.append(run)
    written += after_run(written) if after_run is not None else []
    if commit:
      length = (f"{int(cfg.clsft_steps)} updates" if pl.is_clsft(cfg, run.method)
                else f"{int(cfg.gail_iterations)} iterations")
      git_commit(cfg, written, f"study: {run.method} seed {run.seed} ({length}) finished")
  return done
