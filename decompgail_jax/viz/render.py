"""Top-down matplotlib rendering of a parsed `Scenario`, with logged and simulated agents.

The figure is built once per scenario (`FrameRenderer`): the map is drawn once as static
collections, and `render(step)` only moves the agent boxes, trails, signal dots and the view
window, then rasterises with the Agg canvas (no pyplot, no global backend state). Logged agents
are drawn transparent and simulated agents solid, as in the paper's figures. Agents can be
coloured by a per-agent scalar (`Coloring`); in ego mode the ego box has cyan edges and is
coloured by its own scalar (scene realism) while its neighbours carry theirs (interaction realism).
"""
from __future__ import annotations

import dataclasses
import os
import tempfile

import imageio.v3 as iio
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize, to_rgba_array
from matplotlib.figure import Figure

from decompgail_jax.data import scenario as scn
from decompgail_jax.viz.trajectories import Trajectories, logged_trajectories

BACKGROUND = "#d4d4d4"
LANE_COLOR = "#8a8a8a"
EDGE_COLOR = "#111111"
WHITE, YELLOW = "#ffffff", "#f2c200"
TYPE_COLORS = {scn.TYPE_UNSET: "#7f7f7f", scn.TYPE_VEHICLE: "#1f77b4", scn.TYPE_PEDESTRIAN: "#ff7f0e",
               scn.TYPE_CYCLIST: "#2ca02c", scn.TYPE_OTHER: "#9467bd"}
SDC_COLOR = "#d62728"
EGO_EDGE = "#00e5ff"
SIGNAL_RED, SIGNAL_AMBER, SIGNAL_GREEN, SIGNAL_GREY = "#e41a1c", "#ff9f1c", "#2ecc40", "#7f7f7f"
# TrafficSignalLaneState.State -> (colour, is arrow, is flashing)
SIGNAL_STYLE = {
    scn.SIGNAL_UNKNOWN: (SIGNAL_GREY, False, False),
    scn.SIGNAL_ARROW_STOP: (SIGNAL_RED, True, False),
    scn.SIGNAL_ARROW_CAUTION: (SIGNAL_AMBER, True, False),
    scn.SIGNAL_ARROW_GO: (SIGNAL_GREEN, True, False),
    scn.SIGNAL_STOP: (SIGNAL_RED, False, False),
    scn.SIGNAL_CAUTION: (SIGNAL_AMBER, False, False),
    scn.SIGNAL_GO: (SIGNAL_GREEN, False, False),
    scn.SIGNAL_FLASHING_STOP: (SIGNAL_RED, False, True),
    scn.SIGNAL_FLASHING_CAUTION: (SIGNAL_AMBER, False, True),
}
# map_pb2.RoadLine.RoadLineType -> (colour, dashed, line width)
ROAD_LINE_STYLE = {
    0: (WHITE, False, 0.8),    # UNKNOWN
    1: (WHITE, True, 1.0),     # BROKEN_SINGLE_WHITE
    2: (WHITE, False, 1.0),    # SOLID_SINGLE_WHITE
    3: (WHITE, False, 2.0),    # SOLID_DOUBLE_WHITE
    4: (YELLOW, True, 1.0),    # BROKEN_SINGLE_YELLOW
    5: (YELLOW, True, 2.0),    # BROKEN_DOUBLE_YELLOW
    6: (YELLOW, False, 1.0),   # SOLID_SINGLE_YELLOW
    7: (YELLOW, False, 2.0),   # SOLID_DOUBLE_YELLOW
    8: (YELLOW, True, 2.0),    # PASSING_DOUBLE_YELLOW
}
LOG_ALPHA = 0.3
CMAPS = ("viridis", "RdYlGn")


@dataclasses.dataclass(frozen=True)
class Coloring:
  """Per-agent scalar colouring of the boxes.

  Attributes (A tracks, T drawn steps):
    values: float64 [A, T]; NaN where an agent keeps its type colour.
    cmap: a matplotlib colormap name ("viridis" or "RdYlGn").
    vmin, vmax: colour range.
    label: colorbar label.
    ego_row: track row of the ego (drawn with cyan edges), or None.
  """
  values: np.ndarray
  cmap: str = "viridis"
  vmin: float = 0.0
  vmax: float = 1.0
  label: str = ""
  ego_row: int | None = None


def scalar_coloring(values: np.ndarray, cmap: str = "viridis", label: str = "", vmin: float | None = None,
                    vmax: float | None = None) -> Coloring:
  """A `Coloring` of `values` [A, T]; the range defaults to the finite values' min and max."""
  values = np.asarray(values, np.float64)
  finite = values[np.isfinite(values)]
  lo = float(finite.min()) if vmin is None and finite.size else (0.0 if vmin is None else float(vmin))
  hi = float(finite.max()) if vmax is None and finite.size else (1.0 if vmax is None else float(vmax))
  if hi <= lo:
    hi = lo + 1e-6
  return Coloring(values=values, cmap=cmap, vmin=lo, vmax=hi, label=label)


def ego_coloring(ego_row: int, ego_values: np.ndarray, neighbor_values: np.ndarray, cmap: str = "RdYlGn",
                 vmin: float = 0.0, vmax: float = 1.0, label: str = "realism") -> Coloring:
  """Ego mode: the ego row carries `ego_values` [T] (scene realism), the others `neighbor_values` [A, T]
  (interaction realism with respect to the ego; NaN for agents that are not neighbours)."""
  values = np.array(neighbor_values, np.float64, copy=True)
  values[ego_row] = np.asarray(ego_values, np.float64)
  return Coloring(values=values, cmap=cmap, vmin=float(vmin), vmax=float(vmax), label=label, ego_row=int(ego_row))


def box_corners(x, y, heading, length, width) -> np.ndarray:
  """float64 [n, 4, 2]: the corners of rotated boxes (front-left, front-right, rear-right, rear-left)."""
  x, y, h = (np.asarray(v, np.float64) for v in (x, y, heading))
  hl = 0.5 * np.asarray(length, np.float64)[:, None]
  hw = 0.5 * np.asarray(width, np.float64)[:, None]
  dx = hl * np.array([1.0, 1.0, -1.0, -1.0])
  dy = hw * np.array([1.0, -1.0, -1.0, 1.0])
  c, s = np.cos(h)[:, None], np.sin(h)[:, None]
  return np.stack([x[:, None] + c * dx - s * dy, y[:, None] + s * dx + c * dy], axis=-1)


def _polyline_list(poly: scn.Polylines, sel: np.ndarray | None = None) -> list[np.ndarray]:
  idx = range(poly.num_features) if sel is None else np.nonzero(sel)[0]
  return [poly.points(int(f))[:, :2] for f in idx if poly.count[f] > 0]


class Culled:
  """Map pieces with their bounding boxes, so each frame draws only the pieces inside the view.

  Polylines are cut into pieces of at most `chunk` points (consecutive pieces share a point, so
  the drawn lines stay joined); polygons are kept whole. WOMD maps hold tens of thousands of
  points, most of them outside a 140 m window: culling keeps the per-frame cost small.
  """

  def __init__(self, pieces: list[np.ndarray], chunk: int | None = 24):
    out = []
    for p in pieces:
      if chunk is None or len(p) <= chunk:
        out.append(p)
      else:
        out += [p[i:i + chunk + 1] for i in range(0, len(p) - 1, chunk)]
    self.pieces = out
    self.bbox = (np.asarray([[q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max()] for q in out])
                 if out else np.zeros((0, 4)))
    self.shown: tuple | None = None

  def visible(self, xlo: float, ylo: float, xhi: float, yhi: float) -> np.ndarray:
    b = self.bbox
    return np.nonzero((b[:, 2] >= xlo) & (b[:, 0] <= xhi) & (b[:, 3] >= ylo) & (b[:, 1] <= yhi))[0]


def _track_centre(traj: Trajectories) -> np.ndarray:
  """float64 [T, 2]: the SDC position per step, held over invalid steps (forward then backward fill)."""
  rows = np.nonzero(traj.is_sdc)[0]
  T = traj.num_steps
  if rows.size == 0:
    return np.zeros((T, 2))
  r = int(rows[0])
  v = traj.valid[r]
  if not v.any():
    return np.zeros((T, 2))
  idx = np.where(v, np.arange(T), -1)
  idx = np.maximum.accumulate(idx)
  idx = np.where(idx < 0, int(np.argmax(v)), idx)
  return np.stack([traj.x[r, idx], traj.y[r, idx]], axis=-1)


def draw_map(ax, scenario: scn.Scenario) -> list[tuple]:
  """Draws the static map of `scenario` into `ax` (called once per figure).

  Returns [(collection, Culled, is_polygon)] for `cull_map`, which keeps only the pieces in view.
  """

  culled = []

  def lines(pieces, **kw):
    c = Culled(pieces)
    coll = LineCollection(c.pieces, **kw)
    ax.add_collection(coll)
    culled.append((coll, c, False))

  def polys(pieces, **kw):
    c = Culled(pieces, chunk=None)
    coll = PolyCollection(c.pieces, **kw)
    ax.add_collection(coll)
    culled.append((coll, c, True))

  if scenario.driveways.num_features:
    polys(_polyline_list(scenario.driveways), facecolors="#c4c4c4", edgecolors="#b0b0b0", linewidths=0.5, zorder=0.5)
  if scenario.lanes.num_features:
    lines(_polyline_list(scenario.lanes), colors=LANE_COLOR, linewidths=0.6, zorder=1)
  if scenario.crosswalks.num_features:
    polys(_polyline_list(scenario.crosswalks), facecolors="none", edgecolors=WHITE, hatch="////", linewidths=0.8,
          zorder=1.5)
  if scenario.speed_bumps.num_features:
    polys(_polyline_list(scenario.speed_bumps), facecolors="#e6a23c", edgecolors="#b07010", alpha=0.7,
          linewidths=0.5, zorder=1.5)
  rl = scenario.road_lines
  if rl.num_features:
    types = np.where(np.isin(rl.feature_type, list(ROAD_LINE_STYLE)), rl.feature_type, 0)
    for t, (color, dashed, lw) in ROAD_LINE_STYLE.items():
      sel = types == t
      if sel.any():
        lines(_polyline_list(rl, sel), colors=color, linewidths=lw, linestyles=(0, (4, 4)) if dashed else "solid",
              zorder=2)
  if scenario.road_edges.num_features:
    lines(_polyline_list(scenario.road_edges), colors=EDGE_COLOR, linewidths=1.4, zorder=2.5)
  ss = scenario.stop_signs
  if ss.feature_id.shape[0]:
    ax.scatter(ss.position[:, 0], ss.position[:, 1], marker="8", s=110, c="#d00000", edgecolors="white",
               linewidths=1.5, zorder=4)
  return culled


def cull_map(culled: list[tuple], xlo: float, ylo: float, xhi: float, yhi: float) -> None:
  """Sets each map collection to its pieces inside the window (no-op when the selection is unchanged)."""
  for coll, c, is_poly in culled:
    idx = c.visible(xlo, ylo, xhi, yhi)
    key = (idx.size, idx[:1].tobytes(), idx[-1:].tobytes(), int(idx.sum()))
    if key == c.shown:
      continue
    c.shown = key
    pieces = [c.pieces[i] for i in idx]
    if is_poly:
      coll.set_verts(pieces)
    else:
      coll.set_segments(pieces)


class ScenePainter:
  """Draws one scenario into one matplotlib Axes; `update(step)` moves only the dynamic artists.

  Args:
    ax: the Axes (of a Figure with an Agg canvas).
    scenario: the parsed scenario (its map and logged tracks).
    sim: simulated trajectories (rows aligned with the tracks) or None for the log only.
    coloring: per-agent scalar colouring of the simulated (else logged) boxes, or None.
    radius: half-width of the square view window in metres, centred on the SDC.
    trail: steps of trail behind each box.
    title: draw the scenario id and step as the title.
  """

  def __init__(self, ax, scenario: scn.Scenario, sim: Trajectories | None = None, coloring: Coloring | None = None,
               radius: float = 70.0, trail: int = 10, title: bool = True):

    self.ax, self.scenario, self.sim, self.coloring = ax, scenario, sim, coloring
    self.radius, self.trail = float(radius), int(trail)
    T = sim.num_steps if sim is not None else scenario.num_steps
    self.log = logged_trajectories(scenario, T)
    self.num_steps = T
    self.centre = _track_centre(sim if sim is not None else self.log)
    base = to_rgba_array([TYPE_COLORS.get(int(t), TYPE_COLORS[scn.TYPE_UNSET]) for t in self.log.object_type])
    base[self.log.is_sdc] = to_rgba_array([SDC_COLOR])[0]
    self.type_rgba = base
    if coloring is not None:
      self.cmap = colormaps[coloring.cmap]
      self.norm = Normalize(vmin=coloring.vmin, vmax=coloring.vmax)

    ax.set_facecolor(BACKGROUND)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    self.map_pieces = draw_map(ax, scenario)
    self.sig_round = ax.scatter([], [], marker="o", s=45, linewidths=1.2, zorder=6.5)
    self.sig_arrow = ax.scatter([], [], marker="^", s=55, linewidths=1.2, zorder=6.5)
    a_log = 1.0 if sim is None else LOG_ALPHA
    self.log_boxes = PolyCollection([], edgecolors="black", linewidths=0.5, alpha=a_log, zorder=5)
    self.trails = LineCollection([], linewidths=1.5, zorder=6)
    self.sim_boxes = PolyCollection([], edgecolors="black", linewidths=0.6, zorder=7)
    self.ticks = LineCollection([], colors="black", linewidths=0.8, zorder=7.5)
    self.ego_box = PolyCollection([], facecolors="none", edgecolors=EGO_EDGE, linewidths=1.8, zorder=8)
    for art in (self.log_boxes, self.trails, self.sim_boxes, self.ticks, self.ego_box):
      ax.add_collection(art)
    self.title = ax.set_title("", fontsize=8) if title else None

  # ---- colours -----------------------------------------------------------------------------------
  def _colors(self, rows: np.ndarray, step: int) -> np.ndarray:
    rgba = self.type_rgba[rows].copy()
    if self.coloring is not None:
      v = self.coloring.values[rows, min(step, self.coloring.values.shape[1] - 1)]
      ok = np.isfinite(v)
      if ok.any():
        rgba[ok] = self.cmap(self.norm(v[ok]))
    return rgba

  # ---- per-frame update --------------------------------------------------------------------------
  def _signals(self, step: int) -> None:
    dms = self.scenario.dynamic_map_states
    empty = np.zeros((0, 2))
    if dms.num_steps == 0 or dms.lane_id.shape[0] == 0:
      self.sig_round.set_offsets(empty)
      self.sig_arrow.set_offsets(empty)
      return
    t = min(step, dms.num_steps - 1)
    on = dms.present[t]
    pts, states = dms.stop_point[t, on, :2], dms.state[t, on]
    styles = [SIGNAL_STYLE.get(int(s), SIGNAL_STYLE[scn.SIGNAL_UNKNOWN]) for s in states]
    col = to_rgba_array([c for c, _, _ in styles]) if styles else np.zeros((0, 4))
    arrow = np.asarray([a for _, a, _ in styles], bool)
    flash = np.asarray([f for _, _, f in styles], bool)
    face = col.copy()
    if flash.any():
      face[flash] = (1.0, 1.0, 1.0, 1.0)
    for art, sel in ((self.sig_round, ~arrow), (self.sig_arrow, arrow)):
      art.set_offsets(pts[sel] if sel.any() else empty)
      art.set_facecolors(face[sel])
      art.set_edgecolors(np.where(flash[sel][:, None], col[sel], np.array([[0.0, 0.0, 0.0, 1.0]])))

  def _boxes(self, traj: Trajectories, step: int) -> tuple[np.ndarray, np.ndarray]:
    rows = np.nonzero(traj.valid[:, step])[0]
    corners = box_corners(traj.x[rows, step], traj.y[rows, step], traj.heading[rows, step],
                          traj.length[rows], traj.width[rows])
    return rows, corners

  def _trails(self, traj: Trajectories, rows: np.ndarray, step: int) -> tuple[list[np.ndarray], np.ndarray]:
    """One polyline per agent (its positions over the last `trail` steps, back to its last invalid
    step) and the indices into `rows` of the agents that have one (at least 2 points)."""
    lo = max(0, step - self.trail)
    if step <= lo or rows.size == 0:
      return [], np.zeros(0, np.int64)
    v = traj.valid[rows, lo:step + 1]                                   # [n, k]
    k = v.shape[1]
    # first index of the valid run that ends at `step`
    last_bad = np.where(~v, np.arange(k), -1).max(axis=1)
    xy = np.stack([traj.x[rows, lo:step + 1], traj.y[rows, lo:step + 1]], axis=-1)
    keep = np.nonzero(k - last_bad - 1 >= 2)[0]
    return [xy[i, last_bad[i] + 1:] for i in keep], keep

  def update(self, step: int) -> None:
    """Moves the dynamic artists to `step` (0 <= step < num_steps)."""
    step = int(np.clip(step, 0, self.num_steps - 1))
    self._signals(step)
    moving = self.sim if self.sim is not None else self.log
    rows, corners = self._boxes(self.log, step)
    log_rgba = self.type_rgba[rows] if self.sim is not None else self._colors(rows, step)
    self.log_boxes.set_verts(list(corners))
    self.log_boxes.set_facecolors(log_rgba)
    if self.sim is not None:
      srows, scorners = self._boxes(self.sim, step)
      srgba = self._colors(srows, step)
      self.sim_boxes.set_verts(list(scorners))
      self.sim_boxes.set_facecolors(srgba)
    else:
      srows, scorners, srgba = rows, corners, log_rgba
      self.sim_boxes.set_verts([])
    trails, keep = self._trails(moving, srows, step)
    self.trails.set_segments(trails)
    tc = srgba[keep].copy()
    tc[:, 3] = 0.7
    self.trails.set_colors(tc)
    front = 0.5 * (scorners[:, 0] + scorners[:, 1])
    centre = scorners.mean(axis=1)
    self.ticks.set_segments(list(np.stack([centre, front], axis=1)))
    ego = self.coloring.ego_row if self.coloring is not None else None
    self.ego_box.set_verts([scorners[i] for i in np.nonzero(srows == ego)[0]] if ego is not None else [])
    cx, cy = self.centre[step]
    r = self.radius
    self.ax.set_xlim(cx - r, cx + r)
    self.ax.set_ylim(cy - r, cy + r)
    m = 0.1 * r                       # margin for line widths at the window's border
    cull_map(self.map_pieces, cx - r - m, cy - r - m, cx + r + m, cy + r + m)
    if self.title is not None:
      cur = self.scenario.current_time_index
      self.title.set_text(f"{self.scenario.scenario_id}  step {step}  (t = {(step - cur) / 10:+.1f} s)")

  def colorbar(self, fig, axes=None):
    """Adds the colorbar of the colouring (if any) beside `axes` (default: this painter's Axes)."""
    if self.coloring is None:
      return None
    sm = ScalarMappable(norm=self.norm, cmap=self.cmap)
    return fig.colorbar(sm, ax=axes if axes is not None else self.ax, fraction=0.046, pad=0.02,
                        label=self.coloring.label)


def _new_figure(width_px: int, height_px: int, dpi: int = 100):

  fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
  FigureCanvasAgg(fig)
  return fig


def figure_rgb(fig) -> np.ndarray:
  """uint8 [H, W, 3]: the figure rasterised by its Agg canvas."""
  fig.canvas.draw()
  return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


class FrameRenderer:
  """One reusable figure for one scenario: `render(step)` returns uint8 [H, W, 3] frames.

  Frame sizes are fixed (`size_px` square, even, so that video encoders accept them).
  """

  def __init__(self, scenario: scn.Scenario, sim: Trajectories | None = None, coloring: Coloring | None = None,
               radius: float = 70.0, trail: int = 10, size_px: int = 640, dpi: int = 100):
    size_px = int(size_px) + int(size_px) % 2
    self.fig = _new_figure(size_px, size_px, dpi)
    ax = self.fig.add_axes((0.02, 0.02, 0.80 if coloring is not None else 0.96, 0.92))
    self.painter = ScenePainter(ax, scenario, sim, coloring, radius=radius, trail=trail)
    if coloring is not None:
      cax = self.fig.add_axes((0.86, 0.1, 0.03, 0.76))
      self.fig.colorbar(ScalarMappable(norm=self.painter.norm, cmap=self.painter.cmap), cax=cax,
                        label=coloring.label)

  @property
  def num_steps(self) -> int:
    return self.painter.num_steps

  def render(self, step: int) -> np.ndarray:
    self.painter.update(step)
    return figure_rgb(self.fig)


def render_panels(scenarios, sims=None, colorings=None, steps=None, ncols: int | None = None, radius: float = 70.0,
                  trail: int = 10, panel_px: int = 480, dpi: int = 100) -> np.ndarray:
  """uint8 [H, W, 3]: a grid of panels, panel i showing `scenarios[i]` at `steps[i]`.

  `sims` / `colorings` are per-panel lists (entries may be None); `steps` defaults to each
  scenario's current step. One colorbar is drawn beside the grid when any panel is coloured
  (from the first coloured panel's range).
  """
  n = len(scenarios)
  sims = list(sims) if sims is not None else [None] * n
  colorings = list(colorings) if colorings is not None else [None] * n
  steps = list(steps) if steps is not None else [sc.current_time_index for sc in scenarios]
  ncols = int(ncols or min(n, 4))
  nrows = -(-n // ncols)
  colored = [c for c in colorings if c is not None]
  extra = 0.12 if colored else 0.0
  fig = _new_figure(int(panel_px * ncols * (1 + extra)), int(panel_px * nrows * 1.05), dpi)
  axes = fig.subplots(nrows, ncols, squeeze=False)
  painters = []
  for i, ax in enumerate(axes.ravel()):
    if i >= n:
      ax.set_axis_off()
      continue
    p = ScenePainter(ax, scenarios[i], sims[i], colorings[i], radius=radius, trail=trail)
    p.update(steps[i])
    painters.append(p)
  fig.subplots_adjust(left=0.01, right=0.99 - extra, bottom=0.01, top=0.95, wspace=0.04, hspace=0.12)
  if colored:
    first = next(p for p in painters if p.coloring is not None)
    cax = fig.add_axes((1.0 - extra + 0.02, 0.1, 0.025, 0.8))
    fig.colorbar(ScalarMappable(norm=first.norm, cmap=first.cmap), cax=cax, label=first.coloring.label)
  return figure_rgb(fig)


def render_strip(scenario: scn.Scenario, steps, sim: Trajectories | None = None, coloring: Coloring | None = None,
                 radius: float = 70.0, trail: int = 10, panel_px: int = 480) -> np.ndarray:
  """uint8 [H, W, 3]: one row of frames of one scenario at `steps` (the paper's Figures 5-7 layout)."""
  steps = list(steps)
  k = len(steps)
  return render_panels([scenario] * k, [sim] * k, [coloring] * k, steps, ncols=k, radius=radius, trail=trail,
                       panel_px=panel_px)


def render_grid(scenarios, path: str | os.PathLike | None = None, step: int | None = None, ncols: int = 2,
                radius: float = 70.0, trail: int = 10, panel_px: int = 480) -> np.ndarray:
  """A grid of logged scenes (map, signals by state, agent boxes with trails), optionally saved as PNG.

  `step` defaults to each scenario's current step. Returns uint8 [H, W, 3].
  """
  scenarios = list(scenarios)
  steps = [sc.current_time_index if step is None else min(int(step), sc.num_steps - 1) for sc in scenarios]
  img = render_panels(scenarios, steps=steps, ncols=ncols, radius=radius, trail=trail, panel_px=panel_px)
  if path is not None:
    save_png(path, img)
  return img


def render_frame(scenario: scn.Scenario, step: int, sim: Trajectories | None = None,
                 coloring: Coloring | None = None, radius: float = 70.0, trail: int = 10,
                 size_px: int = 640) -> np.ndarray:
  """uint8 [H, W, 3]: one frame (builds a throw-away `FrameRenderer`; reuse one for many frames)."""
  return FrameRenderer(scenario, sim, coloring, radius=radius, trail=trail, size_px=size_px).render(step)


def atomic_target(path: str | os.PathLike, suffix: str) -> str:
  """A temporary path beside `path` (same directory, same extension) for an atomic write."""
  path = os.fspath(path)
  d = os.path.dirname(os.path.abspath(path))
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
  os.close(fd)
  os.chmod(tmp, 0o644)  # mkstemp makes 0600; the outputs are ordinary files
  return tmp


def save_png(path: str | os.PathLike, image: np.ndarray) -> str:
  """Writes uint8 [H, W, 3] `image` to `path` as PNG, atomically."""

  tmp = atomic_target(path, ".png")
  try:
    iio.imwrite(tmp, np.asarray(image, np.uint8), extension=".png")
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise
  return os.fspath(path)
