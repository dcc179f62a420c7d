"""bin/study: DecompGAIL, PS-GAIL (5 / all) over seeds and the Table 2 ablations, from the shipped BC.

  bin/study [--commit] [--max-runs N] [--only METHOD ...] [--config configs/study.py[:smoke]] [key=value ...]
  bin/study --report-only        # docs/study/README.md and its figures from the committed results
  bin/study --plan               # the runs in order, and which are done

Resumable run by run: a finished run leaves docs/study/runs/<run>/ (its log, evaluation and
run.json) and is skipped next time; an interrupted fine-tune resumes from its checkpoint in
runs/study/. With --commit each finished run and the refreshed report are committed as they land.
"""
from __future__ import annotations

import sys

from decompgail_jax.cli.common import make_parser, run


def main(argv) -> int:
  p = make_parser("study", __doc__.splitlines()[0])
  p.add_argument("--config", default="configs/study.py", help="the study config file")
  p.add_argument("--commit", action="store_true", help="git-commit each finished run's results and the report")
  p.add_argument("--max-runs", type=int, default=-1, help="stop after this many fine-tunes (default: all)")
  p.add_argument("--only", action="append", default=[], metavar="METHOD",
                 help="train only this method's unfinished runs (repeatable); the plan and report stay whole")
  p.add_argument("--report-only", action="store_true", help="rewrite the report from the results; train nothing")
  p.add_argument("--plan", action="store_true", help="print the runs in order with their state; train nothing")
  p.add_argument("overrides", nargs="*", help="config overrides key=value")
  a = p.parse_args(argv)
  from decompgail_jax.configlib import load_config
  from decompgail_jax.study import report, runner

  cfg = load_config(a.config, a.overrides)
  runs = runner.plan(cfg)
  if a.plan:
    for r in runs:  # "part": interrupted (checkpoints, no results yet): it runs first
      state = "done" if runner.is_done(cfg, r) else "part" if runner.interrupted(cfg, r) else "todo"
      print(f"{state}  {r.method:23s} seed {r.seed}  {r.spec}")
    return 0
  write = lambda _paths=None: report.write_report(cfg.out_dir, cfg, len(runs))
  if a.report_only:
    paths = write()
    print(f"study: report {paths[0]}", file=sys.stderr)
    return 0
  runner.run_all(cfg, list(argv), commit=a.commit, max_runs=a.max_runs, after_run=write, only=a.only)
  paths = write()
  if a.commit:
    runner.git_commit(cfg, paths, "study: report")
  print(f"study: report {paths[0]}", file=sys.stderr)
  return 0


if __name__ == "__main__":
  run(main)
