"""runs/demo/report.md: the paper's Table 2 / Figure 3 / Figures 5-7 layouts for the demo's runs,
and a paragraph that states which claims the numbers support, computed from the numbers."""
from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from decompgail_jax.viz import tables


def _meta(ev: dict) -> float:
  return float(ev["buckets"]["realism_meta_metric"])


def _bucket(ev: dict, key: str) -> float:
  return float(ev["buckets"][key])


def _mean_std(evals: Sequence[dict], f) -> tuple[float, float]:
  v = np.asarray([f(e) for e in evals], np.float64)
  return float(v.mean()), float(v.std())


# With one seed and a few scenes, meta-metric gaps below this are not told apart from noise.
MIN_GAP = 0.005


def verdict(gap: float, spread: float = 0.0) -> str:
  """'supported' / 'NOT supported' / 'not distinguishable from noise' for a gap that the claim says is > 0."""
  if abs(gap) <= max(2.0 * spread, MIN_GAP):
    return f"not distinguishable from noise (gap {gap:+.4f}, threshold {max(2.0 * spread, MIN_GAP):.4f})"
  return "supported" if gap > 0 else "NOT supported"


def claims_paragraph(bc: dict, runs: Mapping[str, Sequence[dict]], logs: Mapping[str, Sequence[dict]],
                     seeds: Sequence[int], seed_logs: Mapping[str, Sequence[Sequence[dict]]] | None = None) -> str:
  """Plain statements of what the numbers do and do not support (differences against the seed spread).

  logs: one training log per method (the figure's); seed_logs: every seed's log per method, which
  the discriminator-spread claims average over when given."""
  lines = []
  dm, ds = _mean_std(runs["DecompGAIL"], _meta) if "DecompGAIL" in runs else (float("nan"), 0.0)
  b = _meta(bc)
  n = len(seeds)
  spread = f"(mean over {n} seed{'s' if n > 1 else ''} {list(seeds)}" + (f", std {ds:.4f})" if n > 1 else "; one seed, so no spread estimate)")
  lines.append(f"- **Fine-tuning improves on BC (paper Table 2, 'w/o DecompGAIL')**: {verdict(dm - b, ds)}: "
               f"DecompGAIL meta-metric {dm:.4f} vs BC {b:.4f} {spread}.")
  for name, evs in runs.items():
    if not name.startswith("PS-GAIL"):
      continue
    pm, ps = _mean_std(evs, _meta)
    lines.append(f"- **DecompGAIL beats {name} (paper Q1)**: {verdict(dm - pm, max(ds, ps))}: {dm:.4f} vs {pm:.4f}.")
  # Stability: the discriminator's policy-score spread (Figure 3) over the second half of training,
  # averaged over the seeds' training logs when they are given (else the one log per method).
  def late_std(recs):
    v = [r["disc/policy_score_std"] for r in recs if "disc/policy_score_std" in r]
    return float(np.mean(v[len(v) // 2:])) if v else float("nan")
  by_seed = seed_logs if seed_logs else {k: [v] for k, v in logs.items()}
  pooled = lambda name: float(np.mean([late_std(r) for r in by_seed[name]]))
  if "DecompGAIL" in by_seed:
    d_std = pooled("DecompGAIL")
    n_logs = len(by_seed["DecompGAIL"])
    over = f" (mean over {n_logs} seeds)" if n_logs > 1 else ""
    for name in by_seed:
      if name.startswith("PS-GAIL"):
        p_std = pooled(name)
        v = "supported" if d_std < 0.8 * p_std else ("NOT supported" if d_std > 1.25 * p_std else "not distinguishable")
        lines.append(f"- **Lower discriminator-score variance than {name} (paper Figure 3)**: {v}: "
                     f"mean policy-score std over the second half of training {d_std:.3f} vs {p_std:.3f}{over}.")
  if "PS-GAIL (all)" in runs and "PS-GAIL (5)" in runs:
    a, k5 = _mean_std(runs["PS-GAIL (all)"], _meta)[0], _mean_std(runs["PS-GAIL (5)"], _meta)[0]
    lines.append(f"- **PS-GAIL degrades as the neighbourhood grows (irrelevant interaction misguidance)**: {verdict(k5 - a)}: "
                 f"5 neighbours {k5:.4f} vs all {a:.4f}.")
  lines.append("- **Scale**: this is a synthetic world, a ~1M-parameter policy, minutes of CPU training and a few "
               "validation scenes; the paper's numbers come from 8 GPUs, 44 h of BC and 10 h of fine-tuning on WOMD. "
               "Differences of the size seen here can come from the small evaluation set alone.")
  return "\n".join(lines) + "\n"


# What each baseline row is; listed under the table for the rows present.
BASELINE_NOTES = {
    "Log replay": "the logged future itself (minADE 0: the metrics' reference).",
    "Tokenized log": "the log replayed through the agent vocabulary (the log-replay policy, teacher-forced "
                     "rollouts): the most a policy over these tokens can reach.",
    "Stand-still": "every agent holds its current (step-10) pose for the 8 s.",
    "Constant velocity": "every agent keeps its current velocity and heading.",
}


def write_report(path: str, *, baselines: Mapping[str, dict], bc: dict, runs: Mapping[str, Sequence[dict]],
                 logs: Mapping[str, Sequence[dict]], seeds: Sequence[int], figures: Mapping[str, str],
                 timings: Mapping[str, float | tuple[float, float]], settings: Mapping[str, object],
                 seed_logs: Mapping[str, Sequence[Sequence[dict]]] | None = None) -> str:
  """Writes the report; table rows: the baselines in their given order (bin/demo: `pipeline.BASELINES`),
  BC, then the fine-tuned methods."""
  names, rows = [], []
  for name, ev in baselines.items():
    names.append(name)
    rows.append(tables.table_row(ev))
  names.append("BC (w/o DecompGAIL)")
  rows.append(tables.table_row(bc))
  for name, evs in runs.items():
    names.append(name)
    rows.append(tables.mean_std_row(evs) if len(evs) > 1 else tables.table_row(evs[0]))
  rel = lambda p: os.path.relpath(p, os.path.dirname(os.path.abspath(path)))
  cmd = " ".join(str(a) for a in settings.get("argv", [])) or "bin/demo"
  out = ["# DecompGAIL demo report", "",
         f"Generated by `{cmd}`. Every number below comes from the runs in this folder.", "",
         "## Settings", ""]
  out += [f"- {k}: {v}" for k, v in settings.items() if k != "argv"]
  out += ["", "## Realism on the synthetic validation split (paper Table 2 layout)", "",
          "JAX WOSAC 2025 metrics (identical to the official evaluator within 5e-7), "
          f"{settings.get('rollouts per scene', 32)} rollouts per scene.", "",
          tables.markdown_table(names, rows), ""]
  notes = [f"- {name}: {BASELINE_NOTES[name]}" for name in baselines if name in BASELINE_NOTES]
  if notes:
    out += ["Baselines, in the order of the table:", ""] + notes + [""]
  if "stability" in figures:
    out += ["## Training stability (paper Figure 3 layout)", "",
            "Left: the discriminator's mean score on policy samples (scene realism S for DecompGAIL, D for PS-GAIL) "
            "with a one-std band; right: the meta-metric on the fixed validation subset during fine-tuning.", "",
            f"![stability]({rel(figures['stability'])})", ""]
  if "reward" in figures:
    out += ["## Per-agent rewards in a DecompGAIL rollout (paper Figure 5 layout)", "",
            "Simulated agents solid, logged agents transparent; colour = the agent reward r_t^i of the decomposed "
            "discriminator at each 0.5 s decision.", "", f"![rewards]({rel(figures['reward'])})", ""]
  if "realism" in figures:
    out += ["## Scene and interaction realism around the ego (paper Figures 6-7 layout)", "",
            "The ego (SDC, cyan edge) is coloured by its scene realism S_t; its neighbours by their interaction "
            "realism I_t^ij with the ego.", "", f"![realism]({rel(figures['realism'])})", ""]
  out += ["## What the numbers support", "", claims_paragraph(bc, runs, logs, seeds, seed_logs), "",
          "## Time on this machine", ""]
  if any(isinstance(v, tuple) for v in timings.values()):
    out += ["Over every sitting of this workdir (a rerun reuses finished stages; the second number is this "
            "sitting's):", ""]
  out += [f"- {k}: {v[0]:.0f} s (this sitting {v[1]:.0f} s)" if isinstance(v, tuple) else f"- {k}: {v:.0f} s"
          for k, v in timings.items()]
  out.append("")
  tmp = f"{path}.tmp-{os.getpid()}"
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(tmp, "w") as f:
    f.write("\n".join(out))
  os.replace(tmp, path)
  return path
