"""Host driver: WOSAC metrics for many scenes in jitted, padded batches (`evaluate_rollouts`).

Scenes are trimmed to the real sizes of the whole set (agents, road-edge points, lane points, signal
lanes, evaluated slots), rounded up to a few buckets so a whole evaluation compiles once; the last
batch is padded by repeating a scene and the copies are dropped. Trimming only removes padding, so
results do not depend on the cache's maxima (but trimmed scenes run much faster).
"""
from __future__ import annotations

import functools
import math
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.data.scene import Scene
from decompgail_jax.errors import UserError
from decompgail_jax.metrics import wosac
from decompgail_jax.metrics.map_features import SearchConfig
from decompgail_jax.metrics.config import MetricsConfig, load_config
from decompgail_jax.metrics.wosac import Rollouts


def bucket(n: int, minimum: int = 1) -> int:
  """n rounded up to a multiple of 2**(floor(log2 n) - 2) (at most 25% padding), at least `minimum`."""
  n = max(int(n), minimum)
  step = 2 ** max(int(math.floor(math.log2(n))) - 2, 0)
  return int(math.ceil(n / step) * step)


def real_sizes(scene: Scene) -> dict[str, int]:
  """The used sizes of one numpy scene: agents, edge / lane points, signal lanes, evaluated agents."""
  last = lambda m: int(np.flatnonzero(np.asarray(m))[-1]) + 1 if np.any(m) else 0
  lp = np.asarray(scene.lane_poly)
  lane_len = int(np.bincount(lp[lp >= 0]).max()) if np.any(lp >= 0) else 0
  return {"agents": last(scene.agent_mask), "edge": last(np.asarray(scene.edge_poly) >= 0), "lane_len": lane_len,
          "lane": last(np.asarray(scene.lane_poly) >= 0), "signal": last(np.asarray(scene.signal_lane_id) >= 0),
          "eval": int(np.sum(np.asarray(scene.agent_eval) & np.asarray(scene.agent_mask)))}


def check_finite(scene: Scene, rollouts: Rollouts, scenario_id: str) -> None:
  """One-line `UserError` for a NaN / inf in a scene's float fields or in the rollouts of its agents
  (the metrics would turn it into NaN results, or into plausible wrong ones after a max / min)."""
  for k, v in scene.to_dict().items():
    v = np.asarray(v)
    if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v)):
      raise UserError(f"scenario {scenario_id}: scene field {k} has non-finite values (NaN or inf)")
  agents = np.asarray(scene.agent_mask, bool)
  for k in ("x", "y", "z", "heading"):
    v = np.asarray(getattr(rollouts, k))  # [R, A, 80]
    n = min(v.shape[1], agents.shape[0])
    bad = ~np.isfinite(v[:, :n]) & agents[None, :n, None]
    if bad.any():
      r, a, t = (int(i) for i in np.argwhere(bad)[0])
      raise UserError(f"scenario {scenario_id}: rollout field {k} is non-finite (rollout {r}, agent slot {a}, step {t})")


def fit_scene(scene: Scene, agents: int, edge: int, lane: int, signal: int) -> Scene:
  """Slices (dropping padding only) or pads a numpy scene to the given agent / point / signal sizes."""
  sizes = {"agent": agents, "edge": edge, "lane": lane}
  fills = {"agent_id": -1, "edge_poly": -1, "lane_poly": -1, "lane_id": -1, "signal_lane_id": -1}
  out = {}
  for k, v in scene.to_dict().items():
    v = np.asarray(v)
    prefix = k.split("_")[0]
    axis = None
    if prefix in sizes:
      axis, n = 0, sizes[prefix]
    elif k.startswith("signal_"):
      axis, n = (0 if k == "signal_lane_id" else 1), signal
    if axis is not None:
      if v.shape[axis] >= n:
        v = np.take(v, np.arange(n), axis=axis)
      else:
        pad = [(0, 0)] * v.ndim
        pad[axis] = (0, n - v.shape[axis])
        v = np.pad(v, pad, constant_values=fills.get(k, 0))
    out[k] = v
  return Scene.from_dict(out)


def fit_rollouts(r: Rollouts, agents: int) -> Rollouts:
  def f(v):
    v = np.asarray(v, np.float32)
    if v.shape[1] >= agents:
      return v[:, :agents]
    return np.pad(v, [(0, 0), (0, agents - v.shape[1]), (0, 0)])
  return Rollouts(x=f(r.x), y=f(r.y), z=f(r.z), heading=f(r.heading))


def unbatch(tree, n: int | None = None) -> list:
  """A batched pytree (leading axis S) -> list of S numpy pytrees."""
  leaves = jax.tree.leaves(tree)
  n = leaves[0].shape[0] if n is None else n
  return [jax.tree.map(lambda a: np.asarray(a[i]), tree) for i in range(n)]


@functools.lru_cache(maxsize=32)
def make_batch_fn(config: MetricsConfig, max_eval: int, search: SearchConfig | None = None,
                  sample_batch: int | None = None) -> Callable:
  """jit(vmap(metrics)) over a batch of scenes and rollouts (cached per static setting).

  search=None: exact `compute_scene_metrics`, returns (metrics, all-True certificate);
  otherwise `compute_scene_metrics_pruned` with that search: (metrics, certified bool [B]).
  """
  def one(s, r):
    if search is None:
      return wosac.compute_scene_metrics(s, r, config, max_eval=max_eval, sample_batch=sample_batch), jnp.bool_(True)
    return wosac.compute_scene_metrics_pruned(s, r, config, max_eval=max_eval, search=search,
                                              sample_batch=sample_batch)
  return jax.jit(jax.vmap(one))


def evaluate_rollouts(scenes, rollouts, config: MetricsConfig | str = "2025", *, scenario_ids: Sequence[str] | None = None,
                      batch_size: int = 4, progress: bool = False, timings: dict | None = None,
                      prune: bool = True) -> dict:
  """WOSAC metrics of many scenes: {"scenarios": {id: {field: value}}, "aggregate": {...}, "buckets": {...}}.

  Args:
    scenes: a list of numpy `Scene`s or one batched `Scene` (leading axis S).
    rollouts: a list of `Rollouts` (f32 [R, A, 80], the scene's agent order) or one batched `Rollouts`.
    config: a `MetricsConfig` or "2025" / "2024".
    scenario_ids: keys of the result (default: "0", "1", ...).
    batch_size: scenes per jitted call.
    timings: if a dict, receives "compile_s" (first batch, including compilation) and "run_s" (the rest).
    prune: use the certified pruned map searches (scenes whose certificate fails are recomputed with
      the exact brute-force searches, so the result is the same either way).
  """
  if isinstance(config, str):
    config = load_config(config)
  if isinstance(scenes, Scene):
    scenes = unbatch(scenes)
  if isinstance(rollouts, Rollouts):
    rollouts = unbatch(rollouts)
  if len(scenes) != len(rollouts):
    raise UserError(f"evaluate_rollouts: {len(scenes)} scenes but {len(rollouts)} rollout sets")
  if not scenes:
    raise UserError("evaluate_rollouts: no scenes")
  ids = [str(i) for i in range(len(scenes))] if scenario_ids is None else [str(s) for s in scenario_ids]
  for sid, s, r in zip(ids, scenes, rollouts):
    check_finite(s, r, sid)
  sizes = [real_sizes(s) for s in scenes]
  for sid, sz in zip(ids, sizes):
    if sz["edge"] == 0:
      raise UserError(f"scenario {sid}: no road edges (the official code raises 'Missing road edges.')")
    if sz["eval"] == 0:
      raise UserError(f"scenario {sid}: no evaluated agent")
  R = {np.asarray(r.x).shape[0] for r in rollouts}
  if len(R) != 1:
    raise UserError(f"evaluate_rollouts: scenarios have different rollout counts {sorted(R)}")
  A = bucket(max(s["agents"] for s in sizes), 8)
  E = bucket(max(s["edge"] for s in sizes), 16)
  N = bucket(max(s["lane"] for s in sizes), 16)
  L = bucket(max(s["signal"] for s in sizes), 1)
  K = min(bucket(max(s["eval"] for s in sizes), 4), A)
  search = SearchConfig(prune=True, max_lane_len=bucket(max(s["lane_len"] for s in sizes), 8)) if prune else None
  fn = make_batch_fn(config, K, search)
  fitted_s = [fit_scene(s, A, E, N, L) for s in scenes]
  fitted_r = [fit_rollouts(r, A) for r in rollouts]
  bs = max(1, min(batch_size, len(scenes)))
  results = {}
  bar = None
  if progress:
    from tqdm import tqdm
    bar = tqdm(total=len(scenes), desc="metrics", unit="scenario")
  t_first = t_rest = 0.0
  redo = []

  def run_batches(fn, order, bar):
    nonlocal t_first, t_rest
    for b0 in range(0, len(order), bs):
      idx = order[b0:b0 + bs]
      take = idx + [idx[-1]] * (bs - len(idx))
      sb = jax.tree.map(lambda *a: np.stack(a), *[fitted_s[i] for i in take])
      rb = jax.tree.map(lambda *a: np.stack(a), *[fitted_r[i] for i in take])
      t0 = time.perf_counter()
      out, cert = jax.device_get(fn(sb, rb))
      dt = time.perf_counter() - t0
      if b0 == 0 and not results:
        t_first = dt
      else:
        t_rest += dt
      for j, i in enumerate(idx):
        if not cert[j]:
          redo.append(i)
          continue
        results[ids[i]] = {k: float(np.float32(out[k][j])) for k in wosac.METRIC_FIELDS}
      if bar is not None:
        bar.update(len(idx))
  run_batches(fn, list(range(len(scenes))), bar)
  if bar is not None:
    bar.close()
  n_redo = len(redo)
  if redo:
    pending, redo[:] = list(redo), []
    run_batches(make_batch_fn(config, K, None), pending, None)
  results = {s: results[s] for s in ids}
  if timings is not None:
    timings.update(compile_s=t_first, run_s=t_rest, batches=math.ceil(len(scenes) / bs), batch_size=bs,
                   uncertified=n_redo,
                   padded_sizes=dict(agents=A, edge=E, lane=N, signal=L, eval=K))
  agg = wosac.aggregate(list(results.values()))
  return {"scenarios": results, "aggregate": agg, "buckets": wosac.buckets(agg, config)}
