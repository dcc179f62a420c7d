"""A BC policy's learning curve: open-loop loss / accuracy from its training log and closed-loop
realism at its checkpoints, with baseline levels as dashed lines.

Left: train and validation loss; middle: train and validation accuracy; right: the closed-loop
meta-metric (left axis) and minADE / collision rate (right axis) at the evaluated checkpoints.
"""
from __future__ import annotations

import os
from typing import Mapping, Sequence

from decompgail_jax.errors import UserError
from decompgail_jax.viz.figures import save_figure, series


def learning_curve_figure(records: Sequence[dict], closed_loop: Mapping[int, Mapping[str, float]],
                          path: str | os.PathLike, baselines: Mapping[str, Mapping[str, float]] | None = None,
                          dpi: int = 120) -> str:
  """Writes the three panels as PNG to `path` (atomically) and returns the path.

  records: the training log (bin/train_bc's metrics.jsonl records: step, loss, accuracy, val_loss,
  val_accuracy); closed_loop: {update: WOSAC buckets (realism_meta_metric, min_ade,
  simulated_collision_rate)}; baselines: {name: buckets}, drawn as dashed meta-metric levels.
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  if not records:
    raise UserError("learning curve: the training log has no records")
  fig = Figure(figsize=(14, 4), dpi=dpi)
  FigureCanvasAgg(fig)
  ax_l, ax_a, ax_m = fig.subplots(1, 3)
  for ax, key, label in ((ax_l, "loss", "loss"), (ax_a, "accuracy", "accuracy")):
    for k, name, style in ((key, "train", "-"), (f"val_{key}", "validation", "o-")):
      x, y = series(records, k)
      if x.size:
        ax.plot(x, y, style, lw=1.4, ms=4, label=name)
    ax.set(xlabel="update", ylabel=label, title=f"BC {label} (teacher forcing)")
  steps = sorted(int(s) for s in closed_loop)
  if steps:
    mm = [closed_loop[s]["realism_meta_metric"] for s in steps]
    ax_m.plot(steps, mm, "o-", color="C0", lw=1.6, label="BC meta-metric")
    for i, (name, b) in enumerate((baselines or {}).items()):
      ax_m.axhline(b["realism_meta_metric"], color=f"C{i + 3}", ls="--", lw=0.9, label=name)
    ax_r = ax_m.twinx()
    ax_r.plot(steps, [closed_loop[s]["min_ade"] for s in steps], "s-", color="C1", lw=1.2, label="minADE (m)")
    ax_r.plot(steps, [10 * closed_loop[s]["simulated_collision_rate"] for s in steps], "^-", color="C2", lw=1.2,
              label="10 x collision rate")
    ax_r.set_ylabel("minADE (m) / 10 x collision rate")
    h1, l1 = ax_m.get_legend_handles_labels()
    h2, l2 = ax_r.get_legend_handles_labels()
    ax_m.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower right")
  else:
    ax_m.text(0.5, 0.5, "no closed-loop evaluation", ha="center", va="center", transform=ax_m.transAxes, color="grey")
  ax_m.set(xlabel="update", ylabel="realism meta-metric", title="Closed loop (WOSAC 2025, JAX)")
  for ax in (ax_l, ax_a, ax_m):
    ax.grid(alpha=0.3)
  for ax in (ax_l, ax_a):
    ax.legend(fontsize=8)
  return save_figure(fig, path)
