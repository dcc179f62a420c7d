"""docs/study/README.md from the committed results alone: the Table 1 / Table 2 layouts (mean ± std
over seeds), the Figure 3 stability plot, the meta-metric and collision rate over fine-tuning for
every method, the reward-coloured rollouts, and the claims, each computed from the numbers with a
margin of twice the larger measured spread (seeds for the fine-tunes, rollout seeds for BC)."""
from __future__ import annotations

import glob
import json
import os
from typing import Mapping, Sequence

import numpy as np

from decompgail_jax.demo.report import BASELINE_NOTES, MIN_GAP
from decompgail_jax.demo.pipeline import BASELINES
from decompgail_jax.viz import figures, tables

META = ("buckets", "realism_meta_metric")
COLLISION = ("aggregate", "collision_indication_likelihood")


def _get(ev: dict, where: tuple[str, str]) -> float:
  return float(ev[where[0]][where[1]])


def load_results(out_dir: str) -> dict:
  """{baselines: {label: eval}, bc: [eval per rollout seed], runs: {method: [(run.json, eval, log)]}}."""
  base = {}
  for kind, label in BASELINES:
    p = os.path.join(out_dir, "baselines", f"{kind}.json")
    if os.path.isfile(p):
      base[label] = tables.load_eval(p)
  bc = [tables.load_eval(p) for p in sorted(glob.glob(os.path.join(out_dir, "runs", "bc", "eval_seed*.json")))]
  runs: dict[str, list] = {}
  for rj in sorted(glob.glob(os.path.join(out_dir, "runs", "*", "run.json"))):
    d = os.path.dirname(rj)
    with open(rj) as f:
      meta = json.load(f)
    runs.setdefault(meta["method"], []).append(
        (meta, tables.load_eval(os.path.join(d, "eval.json")), figures.read_jsonl(os.path.join(d, "metrics.jsonl"))))
  for v in runs.values():
    v.sort(key=lambda t: t[0]["seed"])
  return {"baselines": base, "bc": bc, "runs": runs}


def _ms(evals: Sequence[dict], where) -> tuple[float, float, int]:
  v = np.asarray([_get(e, where) for e in evals], np.float64)
  return float(v.mean()), float(v.std()), len(v)


def compare(name: str, a: Sequence[dict], b: Sequence[dict], where=META, what="meta-metric", b_name="BC",
            min_a: int = 1, min_b: int = 1, a_name: str = "DecompGAIL") -> str:
  """One claim 'a > b': supported when the gap of the means exceeds twice the larger spread (and MIN_GAP).

  min_a / min_b: the runs (training seeds) a side needs before a verdict; with fewer, a fine-tune's
  seed-to-seed spread is unmeasured and the line says the claim is not testable yet."""
  (ma, sa, na), (mb, sb, nb) = _ms(a, where), _ms(b, where)
  gap, margin = ma - mb, max(2.0 * max(sa, sb), MIN_GAP)
  few = " (one run each side: no spread measured, so the margin is the floor)" if na == 1 and nb == 1 else ""
  short = [f"{n} needs >= {k} seeds, has {m}" for n, k, m in ((a_name, min_a, na), (b_name, min_b, nb)) if m < k]
  if short:
    v = f"not testable yet ({'; '.join(short)}: seed-to-seed noise unmeasured)"
    few = ""
  elif abs(gap) <= margin:
    v = "not distinguishable from noise"
  else:
    v = "supported" if gap > 0 else "NOT supported (the opposite holds)"
  return (f"- **{name}**: {v}: {what} {ma:.4f} ± {sa:.4f} (n={na}) vs {b_name} {mb:.4f} ± {sb:.4f} (n={nb}); "
          f"gap {gap:+.4f}, margin {margin:.4f}{few}.")


def claims(res: dict, main: Sequence[str], ablations: Sequence[str], init_from: Mapping[str, str] = {}) -> str:
  """The claims' lines; `init_from`: {method: the method whose policy it fine-tunes} (configs/study.py)."""
  runs, bc = res["runs"], res["bc"]
  evals = {m: [e for _, e, _ in v] for m, v in runs.items()}
  out = []
  if "DecompGAIL" in evals and bc:
    # BC's spread is over rollout seeds of one model; the fine-tune's must be over training seeds.
    out.append(compare("DecompGAIL above BC on the meta-metric (paper Table 1)", evals["DecompGAIL"], bc, min_a=2))
    out.append(compare("DecompGAIL above BC on collision likelihood", evals["DecompGAIL"], bc, COLLISION,
                       "collision likelihood", min_a=2))
  for m in main:
    if m != "DecompGAIL" and m not in init_from and m in evals and "DecompGAIL" in evals:
      out.append(compare(f"DecompGAIL above {m} (paper Q1)", evals["DecompGAIL"], evals[m], b_name=m,
                         min_a=2, min_b=2))
  for m, source in init_from.items():  # the paper's Table 1 setting: DecompGAIL fine-tunes CAT-K's policy
    if m in evals and source in evals:
      out.append(compare(f"{m} above {source}, the policy it fine-tunes (paper Table 1)", evals[m], evals[source],
                         b_name=source, min_a=2, min_b=2, a_name=m))
  if "PS-GAIL (5)" in evals and "PS-GAIL (all)" in evals:
    out.append(compare("PS-GAIL degrades as its neighbourhood grows (5 above all)", evals["PS-GAIL (5)"],
                       evals["PS-GAIL (all)"], b_name="PS-GAIL (all)", min_a=2, min_b=2,
                       a_name="PS-GAIL (5)"))
  for m in ablations:  # one seed per ablation (the minimum): DecompGAIL's seed spread is the margin
    if m in evals and "DecompGAIL" in evals:
      out.append(compare(f"the full DecompGAIL above {m} (paper Table 2)", evals["DecompGAIL"], evals[m], b_name=m,
                         min_a=2))
  # Stability (Figure 3): the discriminator's policy-score spread over the second half of training.
  def late(log):
    v = [r["disc/policy_score_std"] for r in log if "disc/policy_score_std" in r]
    return float(np.mean(v[len(v) // 2:])) if v else float("nan")
  if "DecompGAIL" in runs:
    d = [late(log) for _, _, log in runs["DecompGAIL"]]
    for m in main:
      if m.startswith("PS-GAIL") and m in runs:
        p = [late(log) for _, _, log in runs[m]]
        dm, pm = float(np.mean(d)), float(np.mean(p))
        margin = 2.0 * max(float(np.std(d)), float(np.std(p)))
        v = ("not testable yet (needs >= 2 seeds each)" if min(len(d), len(p)) < 2 else
             "supported" if pm - dm > margin else "NOT supported" if dm - pm > margin else "not distinguishable")
        out.append(f"- **Lower discriminator-score spread than {m} (paper Figure 3)**: {v}: policy-score std over "
                   f"the second half of training {dm:.3f} (n={len(d)}) vs {pm:.3f} (n={len(p)}), margin {margin:.3f}.")
  if not out:
    out.append("- No fine-tune has finished yet.")
  return "\n".join(out) + "\n"


def _logged(method_runs: Sequence, key: str) -> bool:
  """Whether any of a method's run logs holds `key`."""
  return any(key in r for _, _, log in method_runs for r in log)


def _mean_curve(logs: Sequence[Sequence[dict]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(steps, mean, std over logs) of `key` at the steps every log has."""
  series = [figures.series(log, key) for log in logs]
  series = [s for s in series if s[0].size]
  if not series:
    return np.zeros(0), np.zeros(0), np.zeros(0)
  steps = sorted(set.intersection(*[set(s[0].tolist()) for s in series]))
  vals = np.asarray([[dict(zip(x.tolist(), y.tolist()))[t] for t in steps] for x, y in series])
  return np.asarray(steps), vals.mean(0), vals.std(0)


def curves_figure(runs: Mapping[str, list], path: str) -> str:
  """Meta-metric and collision rate on the fine-tunes' validation subset vs iteration, mean ± std over seeds."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  fig = Figure(figsize=(11, 4), dpi=110)
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, 2)
  for ax, key, label in ((axes[0], "eval/realism_meta_metric", "realism meta-metric"),
                         (axes[1], "eval/simulated_collision_rate", "simulated collision rate")):
    for i, (m, v) in enumerate(runs.items()):
      x, mu, sd = _mean_curve([log for _, _, log in v], key)
      if x.size:
        ax.plot(x, mu, color=f"C{i % 10}", marker="o", ms=3, lw=1.4, label=f"{m} (n={len(v)})")
        if len(v) > 1:
          ax.fill_between(x, mu - sd, mu + sd, color=f"C{i % 10}", alpha=0.15, linewidth=0)
    ax.set(xlabel="fine-tuning iteration", ylabel=label, title=f"{label} (validation subset)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  return figures.save_figure(fig, path)


def stability_figure(runs: Mapping[str, list], main: Sequence[str], path: str) -> str:
  """Figure 3 with each main method's seeds averaged (mean score, mean within-batch std, mean meta-metric)."""
  logs = {}
  for m in main:
    if m not in runs or not _logged(runs[m], "disc/policy_score_std"):
      continue  # not a GAIL run (CAT-K's closed-loop SFT has no discriminator)
    recs = {}
    for key in ("disc/policy_score_mean", "disc/policy_score_std", "eval/metametric"):
      x, mu, _ = _mean_curve([log for _, _, log in runs[m]], key)
      for t, val in zip(x, mu):
        recs.setdefault(int(t), {"step": int(t)})[key] = float(val)
    logs[f"{m} (n={len(runs[m])})"] = [recs[t] for t in sorted(recs)]
  return figures.stability_figure(logs, path)


def write_report(out_dir: str, cfg, total_runs: int) -> list[str]:
  """OUT/README.md plus OUT/figures/{stability,curves}.png; returns the paths written."""
  res = load_results(out_dir)
  runs, bc = res["runs"], res["bc"]
  main, abl = list(cfg.main_methods), list(cfg.ablations)
  names, rows = [], []
  for label, ev in res["baselines"].items():
    names.append(label)
    rows.append(tables.table_row(ev))
  if bc:
    names.append(f"BC ({len(bc)} rollout seeds)")
    rows.append(tables.mean_std_row(bc) if len(bc) > 1 else tables.table_row(bc[0]))
  def method_rows(methods):
    n, r = [], []
    for m in methods:
      if m in runs:
        evs = [e for _, e, _ in runs[m]]
        n.append(f"{m} ({len(evs)} seed{'s' if len(evs) > 1 else ''})")
        r.append(tables.mean_std_row(evs) if len(evs) > 1 else tables.table_row(evs[0]))
    return n, r
  n1, r1 = method_rows(main)
  n2, r2 = method_rows(["DecompGAIL"] + abl)
  done = sum(len(v) for v in runs.values())
  fig_dir = os.path.join(out_dir, "figures")
  written = []
  out = ["# The study: DecompGAIL against PS-GAIL, CAT-K's closed-loop SFT and its ablations, from the shipped BC", "",
         f"Generated by `bin/study --report-only` from the results in `runs/` ({done} of {total_runs} fine-tunes "
         "done; each row's run.json holds its command, code commit and time).", "",
         "## Settings", "",
         f"- BC: `{cfg.bc_init or 'trained here'}`; fine-tunes of {int(cfg.gail_iterations)} iterations of "
         f"{int(cfg.gail_batch)} training scenes; overrides {list(cfg.gail_overrides)}.",
         *([f"- {', '.join(cfg.clsft_methods)}: CAT-K's closed-loop SFT (`bin/train_clsft`, configs/clsft.py), "
            f"{int(cfg.clsft_steps)} updates from the same BC."] if cfg.get("clsft_methods") else []),
         *[f"- {m}: the same fine-tune from the last checkpoint of {s}'s run with the same seed."
           for m, s in cfg.get("init_from", {}).items()],
         f"- Evaluation: the same {int(cfg.eval_scenes)} validation scenes x {int(cfg.num_rollouts)} rollouts for every "
         f"row, top-{int(cfg.top_k)} sampling at temperature 1, JAX WOSAC 2025 metrics. BC is scored with rollout "
         f"seeds {list(cfg.eval_seeds)} (its evaluation noise); each fine-tune with seed {int(cfg.eval_seeds[0])}.",
         f"- Seeds: {list(cfg.main_seeds)} for the main methods, {list(cfg.ablation_seeds)} for the ablations. "
         "± is the population std over seeds.", "",
         "## Main comparison (paper Table 1 layout)", "", tables.markdown_table(names + n1, rows + r1), ""]
  notes = [f"- {k}: {v}" for k, v in BASELINE_NOTES.items() if k in res["baselines"]]
  out += notes + [""] if notes else []
  if len(n2) > 1:
    out += ["## Ablations (paper Table 2 layout)", "", tables.markdown_table(n2, r2), ""]
  # GAIL runs only: CAT-K's closed-loop SFT logs neither closed-loop curves nor a discriminator
  gail_runs = {m: v for m, v in runs.items() if _logged(v, "eval/realism_meta_metric")}
  if gail_runs:
    written.append(curves_figure(gail_runs, os.path.join(fig_dir, "curves.png")))
    out += ["## Realism and collisions during fine-tuning", "",
            f"On the first {int(cfg.gail_eval_scenes)} validation scenes every {int(cfg.gail_eval_every)} iterations "
            "(mean ± std over seeds).", "", "![curves](figures/curves.png)", ""]
    if any(m in runs and _logged(runs[m], "disc/policy_score_std") for m in main):
      written.append(stability_figure(runs, main, os.path.join(fig_dir, "stability.png")))
      out += ["## Training stability (paper Figure 3 layout)", "",
              "Left: the discriminator's mean score on policy samples with its within-batch std (seeds averaged); "
              "right: the meta-metric on the validation subset.", "", "![stability](figures/stability.png)", ""]
  for key, title in (("reward", "Per-agent rewards in a DecompGAIL rollout (Figure 5 layout)"),
                     ("realism", "Scene and interaction realism around the ego (Figures 6-7 layout)")):
    if os.path.isfile(os.path.join(fig_dir, f"{key}.png")):
      out += [f"## {title}", "", f"![{key}](figures/{key}.png)", ""]
  out += ["## What the numbers support", "", claims(res, main, abl, dict(cfg.get("init_from", {})))]
  path = os.path.join(out_dir, "README.md")
  tmp = f"{path}.tmp-{os.getpid()}"
  os.makedirs(out_dir, exist_ok=True)
  with open(tmp, "w") as f:
    f.write("\n".join(out))
  os.replace(tmp, path)
  return [path] + written
