"""The paper's Figure 3 (training stability) from JSONL training logs.

Left: the discriminator's mean score on policy samples with a +-1 std band; right: the realism
meta-metric; both over training iterations, one line (one colour) per method. The log keys are
parameters, so any logger's names work.
"""
from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import numpy as np

from decompgail_jax.errors import UserError


def read_jsonl(path: str | os.PathLike) -> list[dict]:
  """The records of a JSON-lines log (blank lines skipped; a bad line is a one-line error)."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: training log not found")
  out = []
  with open(path) as f:
    for i, line in enumerate(f, 1):
      line = line.strip()
      if not line:
        continue
      try:
        rec = json.loads(line)
      except json.JSONDecodeError as e:
        raise UserError(f"{path} line {i}: not valid JSON ({e.msg})") from None
      if isinstance(rec, dict):
        out.append(rec)
  return out


def series(records: Sequence[dict], key: str, step_key: str = "step") -> tuple[np.ndarray, np.ndarray]:
  """(steps, values) float64 [n] of the records holding a finite number under `key`.

  The step is `record[step_key]` where present, else the record's index.
  """
  xs, ys = [], []
  for i, r in enumerate(records):
    v = r.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
      continue
    s = r.get(step_key, i)
    xs.append(float(s) if isinstance(s, (int, float)) else float(i))
    ys.append(float(v))
  return np.asarray(xs, np.float64), np.asarray(ys, np.float64)


def save_figure(fig, path: str | os.PathLike) -> str:
  """Lays out a matplotlib `Figure` and writes it to `path` as PNG, atomically; returns the path."""
  from decompgail_jax.viz.render import atomic_target
  fig.tight_layout()
  tmp = atomic_target(path, ".png")
  try:
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
  return os.fspath(path)


def stability_figure(logs: Mapping[str, str | os.PathLike | Sequence[dict]], path: str | os.PathLike,
                     score_mean_key: str = "disc/policy_score_mean", score_std_key: str = "disc/policy_score_std",
                     metric_key: str = "eval/metametric", step_key: str = "step", equilibrium: float | None = 0.5,
                     dpi: int = 120) -> str:
  """Writes the Figure 3 layout as PNG to `path` (atomically) and returns the path.

  Args:
    logs: {method name: JSONL path or list of records}, one line per method, in this order.
    score_mean_key / score_std_key: the discriminator score mean and std per iteration.
    metric_key: the meta-metric (logged only at evaluation iterations; sparse is fine).
    step_key: the iteration counter in each record.
    equilibrium: a dashed reference line on the score panel (0.5, the GAIL equilibrium), or None.
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  records = {name: (read_jsonl(src) if isinstance(src, (str, os.PathLike)) else list(src)) for name, src in logs.items()}
  fig = Figure(figsize=(11, 4), dpi=dpi)
  FigureCanvasAgg(fig)
  ax_s, ax_m = fig.subplots(1, 2)
  colors = [f"C{i % 10}" for i in range(len(records))]
  plotted = 0
  for (name, recs), color in zip(records.items(), colors):
    x, m = series(recs, score_mean_key, step_key)
    if x.size:
      plotted += 1
      ax_s.plot(x, m, color=color, lw=1.6, label=name)
      sx, s = series(recs, score_std_key, step_key)
      if sx.size:
        std = np.interp(x, sx, s) if sx.size > 1 else np.full_like(m, s[0])
        ax_s.fill_between(x, m - std, m + std, color=color, alpha=0.2, linewidth=0)
    x, v = series(recs, metric_key, step_key)
    if x.size:
      plotted += 1
      ax_m.plot(x, v, color=color, lw=1.6, marker="o", ms=3, label=name)
  if not plotted:
    raise UserError(f"no record of any log holds {score_mean_key!r} or {metric_key!r}: check the log keys")
  if equilibrium is not None:
    ax_s.axhline(equilibrium, color="grey", ls="--", lw=0.8)
  ax_s.set(xlabel="training iteration", ylabel="discriminator score (policy samples)",
           title="Discriminator realism score (mean ± std)")
  ax_m.set(xlabel="training iteration", ylabel="realism meta-metric", title="Realism meta-metric")
  if not ax_m.lines:  # say why the panel is empty rather than leave blank axes
    ax_m.text(0.5, 0.5, f"no {metric_key} in the logs\n(no evaluation during fine-tuning)", ha="center",
              va="center", transform=ax_m.transAxes, color="grey")
  for ax in (ax_s, ax_m):
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=8)
  return save_figure(fig, path)
