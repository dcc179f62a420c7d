"""Matplotlib pictures of parsed scenarios: lanes, road lines and edges, crosswalks, signals, agent boxes."""
from __future__ import annotations

import numpy as np

from decompgail_jax.data.scenario import Scenario

_SIGNAL_COLOURS = {1: "red", 2: "orange", 3: "green", 4: "red", 5: "orange", 6: "green", 7: "red", 8: "orange"}
_TYPE_COLOURS = {1: "tab:blue", 2: "tab:red", 3: "tab:green", 4: "tab:gray"}


def _box(x, y, h, l, w):
  c, s = np.cos(h), np.sin(h)
  dx = np.array([1, 1, -1, -1, 1]) * l / 2
  dy = np.array([1, -1, -1, 1, 1]) * w / 2
  return x + c * dx - s * dy, y + s * dx + c * dy


def draw_scenario(ax, sc: Scenario, step: int | None = None, trail: int = 10) -> None:
  """Draws one scenario at `step` (default: the current step) on a matplotlib axis."""
  t = sc.current_time_index if step is None else step
  for pl, kw in ((sc.lanes, dict(color="0.75", lw=0.6)), (sc.road_lines, dict(color="gold", lw=0.6)),
                 (sc.road_edges, dict(color="k", lw=1.0))):
    for f in range(pl.num_features):
      p = pl.points(f)
      ax.plot(p[:, 0], p[:, 1], **kw)
  for pl, col in ((sc.crosswalks, "0.5"), (sc.speed_bumps, "purple"), (sc.driveways, "tan")):
    for f in range(pl.num_features):
      p = pl.points(f)
      ax.fill(p[:, 0], p[:, 1], color=col, alpha=0.3, lw=0)
  if sc.stop_signs.feature_id.size:
    ax.plot(sc.stop_signs.position[:, 0], sc.stop_signs.position[:, 1], "s", color="red", ms=4)
  dms = sc.dynamic_map_states
  if dms.num_steps:
    td = min(t, dms.num_steps - 1)
    for k in range(dms.lane_id.shape[0]):
      if dms.present[td, k]:
        p = dms.stop_point[td, k]
        ax.plot(p[0], p[1], "o", color=_SIGNAL_COLOURS.get(int(dms.state[td, k]), "0.5"), ms=4)
  tr = sc.tracks
  for a in range(tr.num_tracks):
    col = _TYPE_COLOURS.get(int(tr.object_type[a]), "k")
    if a == sc.sdc_track_index:
      col = "magenta"
    lo = max(0, t - trail)
    v = tr.valid[a, lo:t + 1]
    if v.sum() > 1:
      ax.plot(tr.x[a, lo:t + 1][v], tr.y[a, lo:t + 1][v], color=col, lw=0.8, alpha=0.6)
    if tr.valid[a, t]:
      bx, by = _box(tr.x[a, t], tr.y[a, t], tr.heading[a, t], tr.length[a, t], tr.width[a, t])
      ax.plot(bx, by, color=col, lw=0.8)
  ax.set_aspect("equal")
  ax.set_title(f"{sc.scenario_id} t={t}", fontsize=7)
  ax.tick_params(labelsize=5)


def save_grid(scenarios, path: str, step: int | None = None, cols: int = 3) -> None:
  """Saves a PNG grid of scenarios (atomically)."""
  import os

  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  n = len(scenarios)
  rows = (n + cols - 1) // cols
  fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
  for ax in axes.ravel()[n:]:
    ax.axis("off")
  for ax, sc in zip(axes.ravel(), scenarios):
    draw_scenario(ax, sc, step)
  fig.tight_layout()
  tmp = f"{path}.tmp-{os.getpid()}.png"
  fig.savefig(tmp, dpi=130)
  plt.close(fig)
  os.replace(tmp, path)
