"""bin/evaluate: WOSAC realism metrics (JAX) of rollouts on raw WOMD scenarios, optionally vs the official code.

  bin/evaluate --scenarios 'data/validation/*.tfrecord*' --rollouts rollouts.npz --json out.json
  bin/evaluate --scenarios GLOB --rollouts submission.tar.gz --official --config 2025 --json out.json

The JSON is {"scenarios": {id: {field: value}}, "aggregate": {...}, "buckets": {...}, "num_rollouts": R}
with the field names of the official `SimAgentMetrics`; with --official the official numbers are under
"official" and a side-by-side table with the largest absolute differences is printed. WOSAC scores
exactly 32 rollouts per scenario (its likelihoods depend on R); other counts need --allow-rollouts R.
"""
from __future__ import annotations

import glob
import json
import os
import sys
import tempfile
import time

import numpy as np

from decompgail_jax.cli.common import check_float_rollouts, make_parser, no_files_error, run
from decompgail_jax.errors import UserError

WOSAC_ROLLOUTS = 32  # the challenge's rollouts per scenario (submission.N_ROLLOUTS)


def _write_json(path: str, obj) -> None:
  d = os.path.dirname(os.path.abspath(path))
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=d, prefix=os.path.basename(path) + ".tmp-")
  try:
    with os.fdopen(fd, "w") as f:
      json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def load_scenes(paths: list[str], wanted: set[str] | None = None):
  """Parses the TFRecords (corrupt records reported on stderr and skipped) into metric-ready scenes.

  Returns (scenario ids, scenes, raw scenario records as (path, record index)).
  """
  from decompgail_jax.data import scenario as scn
  from decompgail_jax.metrics.scenes import scene_for_metrics

  ids, scenes = [], []
  for path in paths:
    def report(i, e, path=path):
      print(f"evaluate: warning: skipping {path} record {i}: {' '.join(str(e).split())}", file=sys.stderr)
    for _, sc in scn.read_scenarios(path, on_error=report):
      if wanted is not None and sc.scenario_id not in wanted:
        continue
      ids.append(sc.scenario_id)
      scenes.append(scene_for_metrics(sc))
  return ids, scenes


def format_side_by_side(jax_res: dict, off_res: dict) -> tuple[str, dict[str, float]]:
  from decompgail_jax.metrics.wosac import METRIC_FIELDS

  diffs = {k: max(abs(jax_res[s][k] - off_res[s][k]) for s in off_res) for k in METRIC_FIELDS}
  agg_j = {k: float(np.mean([jax_res[s][k] for s in off_res])) for k in METRIC_FIELDS}
  agg_o = {k: float(np.mean([off_res[s][k] for s in off_res])) for k in METRIC_FIELDS}
  lines = [f"{'field':42s} {'jax':>12s} {'official':>12s} {'max|diff|':>10s}"]
  for k in METRIC_FIELDS:
    lines.append(f"{k:42s} {agg_j[k]:12.6f} {agg_o[k]:12.6f} {diffs[k]:10.2e}")
  return "\n".join(lines), diffs


def main(argv) -> int:
  p = make_parser("evaluate", __doc__.splitlines()[0])
  p.add_argument("--scenarios", required=True, help="glob of WOMD scenario TFRecords")
  p.add_argument("--rollouts", required=True, help=".npz rollouts, or a WOSAC submission (binproto, shards, .tar.gz)")
  p.add_argument("--official", action="store_true", help="also run the official evaluator in .venv-wosac")
  p.add_argument("--config", default="2025", choices=("2025", "2024"))
  p.add_argument("--json", required=True, help="output JSON path")
  p.add_argument("--batch-size", type=int, default=4)
  p.add_argument("--workers", type=int, default=2, help="official evaluator processes (--official)")
  p.add_argument("--allow-rollouts", type=int, default=None, metavar="R",
                 help=f"accept R rollouts per scenario instead of WOSAC's {WOSAC_ROLLOUTS} (not comparable to WOSAC scores)")
  a = p.parse_args(argv)
  if a.batch_size < 1:
    raise UserError(f"--batch-size: must be >= 1, got {a.batch_size}")
  if a.allow_rollouts is not None and a.allow_rollouts < 1:
    raise UserError(f"--allow-rollouts: must be >= 1, got {a.allow_rollouts}")
  if os.path.isdir(a.json):
    raise UserError(f"--json {a.json}: is a folder; give a file path, e.g. {os.path.join(a.json, 'metrics.json')}")
  from decompgail_jax.metrics import evaluate as ev
  from decompgail_jax.metrics import io as mio
  from decompgail_jax.metrics.config import load_config

  config = load_config(a.config)
  paths = sorted(glob.glob(a.scenarios)) if any(c in a.scenarios for c in "*?[") else [a.scenarios]
  paths = [q for q in paths if os.path.isfile(q)]
  if not paths:
    raise no_files_error(a.scenarios, "scenario file")
  rollouts = mio.read_rollouts(a.rollouts)
  check_float_rollouts(rollouts, a.rollouts)
  num_rollouts = int(np.shape(rollouts["x"])[1])
  want = WOSAC_ROLLOUTS if a.allow_rollouts is None else a.allow_rollouts
  if num_rollouts != want:
    hint = f"pass --allow-rollouts {num_rollouts} to score them anyway" if a.allow_rollouts is None else \
        f"--allow-rollouts says {want}"
    raise UserError(f"{a.rollouts}: {num_rollouts} rollouts per scenario, WOSAC scores exactly "
                    f"{WOSAC_ROLLOUTS} ({hint})")
  index = mio.index_by_scenario(rollouts, a.rollouts)
  ids, scenes = load_scenes(paths)
  if not ids:
    raise UserError(f"{a.scenarios}: no readable scenario")
  for sid in ids:
    if sid not in index:
      raise UserError(f"{a.rollouts}: scenario {sid} (from {a.scenarios}) has no rollouts")
  matched = [mio.match_rollouts(rollouts, index[sid], np.asarray(s.agent_id), np.asarray(s.agent_mask), sid, a.rollouts)
             for sid, s in zip(ids, scenes)]
  timings = {}
  t0 = time.perf_counter()
  out = ev.evaluate_rollouts(scenes, matched, config, scenario_ids=ids, batch_size=a.batch_size, progress=True,
                             timings=timings)
  print(f"evaluate: {len(ids)} scenarios in {time.perf_counter() - t0:.1f} s "
        f"(first batch incl. compile {timings['compile_s']:.1f} s)", file=sys.stderr)
  if a.official:
    from decompgail_jax.official import bridge

    ok, why = bridge.ensure_official_env()
    if not ok:
      raise UserError(f"--official: the official evaluator environment is unavailable ({why})")
    npz = a.rollouts
    tmpdir = None
    if not a.rollouts.endswith(".npz"):
      from decompgail_jax.submission import save_rollouts_npz
      tmpdir = tempfile.mkdtemp(prefix="evaluate-")
      npz = os.path.join(tmpdir, "rollouts.npz")
      save_rollouts_npz(npz, rollouts)
    try:
      off = bridge.run_official(paths, npz, a.config, workers=a.workers, scenario_ids=ids, progress=True)
    finally:
      if tmpdir:
        import shutil
        shutil.rmtree(tmpdir, ignore_errors=True)
    off = {s: {k: float(v) for k, v in m.items() if k != "scenario_id"} for s, m in off.items()}
    from decompgail_jax.metrics import wosac
    agg = wosac.aggregate(list(off.values()))
    out["official"] = {"scenarios": off, "aggregate": agg, "buckets": wosac.buckets(agg, config)}
    table, diffs = format_side_by_side(out["scenarios"], off)
    out["max_abs_diff"] = diffs
    print(table)
    print(f"max abs difference over all fields: {max(diffs.values()):.3e}")
  out["num_rollouts"] = num_rollouts
  _write_json(a.json, out)
  agg = out["aggregate"]
  print(f"metametric={agg['metametric']:.6f} minADE={agg['min_average_displacement_error']:.4f} "
        f"scenarios={len(ids)} -> {a.json}")
  return 0


if __name__ == "__main__":
  run(main)
