"""How often the models' fixed neighbour caps bind: sources within each graph's radius, per target.

The policy and the discriminator replace radius graphs by the K nearest sources inside the radius
(models/graph.py). Where a radius holds more than K sources the cap binds and the graph is smaller
than the reference's; these counts, on the scenes as the model sees them, size K.

Targets, as the models build them:
  map_map      every valid map token; sources: the other valid map tokens (pl2pl radius).
  map_agent    every valid (agent, token step); sources: valid map tokens (pl2a radius).
  agent_agent  every valid (agent, token step); sources: the other agents valid at that step (a2a radius).
Token steps are the log's steps 5, 10, ..., 90 (the token ends, smart_catk.md 0.1).

Counts over many scenes are kept as histograms (list: histogram[c] = targets with c sources), keyed
"graph@radius" (e.g. "map_agent@30"), so shards merge by addition and any cap can be read off later.
"""
from __future__ import annotations

import dataclasses

import numpy as np

GRAPHS = ("map_map", "map_agent", "agent_agent")
TOKEN_STEPS = np.arange(5, 91, 5)


@dataclasses.dataclass(frozen=True)
class Radii:
  """The radii (m) of the three graphs."""
  map_map: float
  map_agent: float
  agent_agent: float


def _within(dst: np.ndarray, src: np.ndarray, radius: float) -> np.ndarray:
  """bool [..., D, S]: |src - dst| <= radius, dst [..., D, 2], src [..., S, 2]."""
  # Per coordinate: no [..., D, S, 2] temporary (M = 4096 map tokens make it 256 MiB).
  dx = src[..., None, :, 0] - dst[..., :, None, 0]
  dy = src[..., None, :, 1] - dst[..., :, None, 1]
  return dx * dx + dy * dy <= radius * radius


def _subsample(n: int, max_targets: int | None) -> np.ndarray:
  """i64 [min(n, max_targets)]: evenly spaced indices of n targets (all when max_targets is None)."""
  if max_targets is None or n <= max_targets:
    return np.arange(n)
  return np.linspace(0, n - 1, max_targets).round().astype(np.int64)


@dataclasses.dataclass(frozen=True)
class _Targets:
  """One scene's positions: map f64 [Mv, 2] (valid tokens), map_t i64 [Mt] (map targets, indices into
  map), agents f64 [A, K, 2] at the token steps, valid bool [A, K], and the (agent, step) targets
  agent i64 [Tg], step i64 [Tg]."""
  map: np.ndarray
  map_t: np.ndarray
  agents: np.ndarray
  valid: np.ndarray
  agent: np.ndarray
  step: np.ndarray


def _targets(scene, max_targets: int | None) -> _Targets:
  mpos = np.asarray(scene.map_pos, np.float64)[:, 0]
  mp = mpos[np.asarray(scene.map_mask, bool)]
  steps = TOKEN_STEPS[TOKEN_STEPS < np.asarray(scene.agent_valid).shape[1]]
  av = np.asarray(scene.agent_valid, bool)[:, steps] & np.asarray(scene.agent_mask, bool)[:, None]
  a, k = np.nonzero(av)  # agent-major
  sel = _subsample(len(a), max_targets)
  return _Targets(map=mp, map_t=_subsample(len(mp), max_targets),
                  agents=np.asarray(scene.agent_xyz, np.float64)[:, steps, :2], valid=av, agent=a[sel], step=k[sel])


def _count(t: _Targets, graph: str, radius: float) -> np.ndarray:
  """i32 [targets] of one graph (see the module docstring)."""
  if graph == "map_map":
    w = _within(t.map[t.map_t], t.map, radius)  # [Mt, Mv]
    w[np.arange(len(t.map_t)), t.map_t] = False  # no self-edge
  else:
    tp = t.agents[t.agent, t.step][:, None]  # [Tg, 1, 2]
    if graph == "map_agent":
      w = _within(tp, t.map, radius)[:, 0]  # [Tg, Mv]
    else:
      src = t.agents[:, t.step].transpose(1, 0, 2)  # [Tg, A, 2]: every agent at the target's step
      w = _within(tp, src, radius)[:, 0] & t.valid[:, t.step].T
      w[np.arange(len(t.agent)), t.agent] = False
  return w.sum(-1).astype(np.int32)


def neighbour_counts(scene, radii: Radii, max_targets: int | None = None) -> dict[str, np.ndarray]:
  """Per graph, i32 [targets]: the sources inside the radius of each valid target of one numpy `Scene`.

  max_targets: count at most this many targets per graph (evenly spaced over the valid ones, in
  map-token / agent-major order), which bounds the O(M^2) map-map cost; None counts every target.
  """
  t = _targets(scene, max_targets)
  return {g: _count(t, g, getattr(radii, g)) for g in GRAPHS}


def summarize(counts: dict[str, list[np.ndarray]], caps: dict[str, int]) -> dict[str, dict]:
  """Per graph over many scenes: targets, p50 / p99 / max of the counts, and the fraction of targets
  with more sources than `caps[graph]` (the cap binds). Percentiles as in `histogram_summary`."""
  return {g: histogram_summary(histogram(np.concatenate(counts[g]) if counts[g] else np.zeros(0, np.int32)),
                               caps[g]) for g in GRAPHS}


def histogram(counts: np.ndarray) -> list[int]:
  """hist[c] = number of targets with c sources, c = 0 .. max (empty for no targets)."""
  return np.bincount(np.asarray(counts, np.int64)).tolist()


def add_histograms(acc: dict[str, list[int]], other: dict[str, list[int]]) -> dict[str, list[int]]:
  """Key-wise sum of two histogram dicts (a new dict; lists of different length are zero-padded)."""
  out = dict(acc)
  for key, h in other.items():
    a = out.get(key, [])
    n = max(len(a), len(h))
    out[key] = (np.pad(np.asarray(a, np.int64), (0, n - len(a))) + np.pad(np.asarray(h, np.int64), (0, n - len(h)))).tolist()
  return out


def histogram_summary(hist: list[int], cap: int) -> dict:
  """targets, p50 / p99 (the smallest count with at least 50 % / 99 % of targets at or below it, so an
  integer that is the same from a histogram as from the counts), max, cap, and binds: the fraction of
  targets with more than `cap` sources."""
  h = np.asarray(hist, np.int64)
  n = int(h.sum())
  if n == 0:
    return {"targets": 0, "p50": 0, "p99": 0, "max": 0, "cap": int(cap), "binds": 0.0}
  cdf = np.cumsum(h)
  pct = lambda q: int(np.searchsorted(cdf, q * n))  # first c with cdf[c] >= q * n
  return {"targets": n, "p50": pct(0.5), "p99": pct(0.99), "max": int(np.nonzero(h)[0][-1]), "cap": int(cap),
          "binds": float(h[int(cap) + 1:].sum() / n)}


def graph_key(graph: str, radius: float) -> str:
  """The histogram key of a graph at a radius: "map_agent@30"."""
  return f"{graph}@{radius:g}"


def preset_graphs(presets: dict) -> dict[str, dict[str, tuple[float, int]]]:
  """{preset: {graph: (radius, cap)}} of policy presets given as models/presets.py's PRESETS rows (the
  callers pass them: the data layer imports no model code)."""
  return {name: dict(zip(GRAPHS, zip(row[5:8], row[9:12]))) for name, row in presets.items()}


def scene_histograms(scene, graphs: dict[str, dict[str, tuple[float, int]]], max_targets: int | None = None
                     ) -> dict[str, list[int]]:
  """Histograms of one scene for every distinct (graph, radius) of `graphs` (as `preset_graphs`)."""
  t = _targets(scene, max_targets)
  keys = sorted({(g, float(r)) for spec in graphs.values() for g, (r, _) in spec.items()})
  return {graph_key(g, r): histogram(_count(t, g, r)) for g, r in keys}


def preset_table(hists: dict[str, list[int]], graphs: dict[str, dict[str, tuple[float, int]]]) -> dict:
  """{preset: {graph: histogram_summary at the preset's cap, plus its radius}} from merged histograms."""
  return {name: {g: dict(histogram_summary(hists.get(graph_key(g, r), []), cap), radius=float(r))
                 for g, (r, cap) in spec.items()} for name, spec in graphs.items()}


def format_table(table: dict, title: str = "neighbours within radius per target") -> str:
  """Lines: per preset and graph, radius, targets, p50 / p99 / max, the cap and binds %."""
  lines = [f"{title} (cap binds: more sources than K):"]
  for name, spec in table.items():
    for g, s in spec.items():
      lines.append(f"  {name:6s} {g:12s} r {s['radius']:4g} m  targets {s['targets']:8d}  p50 {s['p50']:4d}  "
                   f"p99 {s['p99']:4d}  max {s['max']:4d}  cap {s['cap']:4d}  binds {100 * s['binds']:6.2f} %")
  return "\n".join(lines)
