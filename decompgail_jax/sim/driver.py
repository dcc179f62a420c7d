"""A jitted rollout program over many scenes: batches, padding, agent buckets, threads, in input order.

  run = make_rollout_fn(model, rcfg, mesh)
  outs = list(rollout_scenes(run, params, table, ((scene, sid) for ...), batch=8, base_key=jax.random.key(0),
                             buckets=(32, 64, 128), threads=2, convert=output.scene_arrays))

Scene s rolls out with fold_in(base_key, s.scenario_index), so the outputs do not depend on the
batch size, the threads or the padding. One XLA:CPU program runs its ops one after another and
leaves part of the cores idle, so two batches in two threads finish sooner than one after the
other (`bin/benchmark rollout_threads`; figures in `docs/performance.md`).
"""
from __future__ import annotations

import collections
import concurrent.futures
from typing import Any, Callable, Iterable, Iterator, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from decompgail_jax.data.loader import empty_scene_like, stack_scenes
from decompgail_jax.data.scene import Scene
from decompgail_jax.sim.rollout import scene_keys


def in_order(fn: Callable[[Any], Any], jobs: Iterable, threads: int, alone: Callable[[Any], bool] | None = None,
             name: str = "driver") -> Iterator:
  """fn(job) for every job, at most `threads` at once; the results in the jobs' order.

  Jobs are drawn lazily, so the next one is built (read, preprocessed) while earlier ones run.
  alone(job) True: that job runs with nothing else in flight (a new program then compiles once,
  not once per thread)."""
  if threads < 1:
    raise ValueError(f"threads={threads} must be >= 1")
  inflight = collections.deque()  # futures, oldest first
  with concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix=name) as pool:
    try:
      for job in jobs:
        while len(inflight) >= threads:
          yield inflight.popleft().result()
        inflight.append(pool.submit(fn, job))
        if alone is not None and alone(job):
          while inflight:
            yield inflight.popleft().result()
      while inflight:
        yield inflight.popleft().result()
    except BaseException:  # an error, or the caller stopped early: drop what has not started
      for f in inflight:
        f.cancel()
      raise


def map_batches(fn: Callable[[list], Sequence[Any]], items: Sequence[Any], batch: int, threads: int = 1) -> list:
  """fn(chunk) for consecutive chunks of `batch` items, `threads` chunks at a time; the per-item
  results in `items`' order.

  The last chunk is padded with copies of its last item (so one compiled shape serves every chunk)
  and the results of the padding are dropped; fn must return one result per item of its chunk."""
  if batch < 1 or threads < 1:
    raise ValueError(f"map_batches: batch={batch} and threads={threads} must be >= 1")
  items = list(items)

  def one(start):
    chunk = items[start:start + batch]
    n = len(chunk)
    out = list(fn(chunk + [chunk[-1]] * (batch - n)))
    if len(out) != batch:
      raise ValueError(f"map_batches: fn returned {len(out)} results for a chunk of {batch}")
    return out[:n]

  starts = range(0, len(items), batch)
  if threads == 1 or len(starts) <= 1:
    return [r for s in starts for r in one(s)]
  return [r for part in in_order(one, starts, threads, name="batches") for r in part]


def cut_agents(scenes: Scene, n: int) -> Scene:
  """A stacked Scene with its agent axis (axis 1 of every agent_* field) cut to n slots."""
  d = scenes.to_dict()
  return type(scenes).from_dict({k: (v[:, :n] if k.startswith("agent_") else v) for k, v in d.items()})


def pick_bucket(buckets: Sequence[int], scenes: Sequence[Scene]) -> int:
  """The smallest bucket that holds every real agent of `scenes`."""
  need = max(int(np.sum(s.agent_mask)) for s in scenes)
  for b in sorted(buckets):
    if b >= need:
      return b
  raise ValueError(f"no agent bucket of {sorted(buckets)} holds {need} agents")


def scene_slices(out, scenes: Scene, ids: Sequence[Any]) -> list:
  """The default conversion: one numpy output pytree per scene (the batch axis taken off)."""
  return [jax.tree.map(lambda a, i=i: a[i], out) for i in range(len(ids))]


def _chunks(items: Iterable, batch: int) -> Iterator[list]:
  chunk = []
  for item in items:
    chunk.append(item)
    if len(chunk) == batch:
      yield chunk
      chunk = []
  if chunk:
    yield chunk


def rollout_scenes(run, params, table, items: Iterable[tuple[Scene, Any]], batch: int, base_key, *,
                   buckets: Sequence[int] | None = None, mesh: Mesh | None = None, threads: int = 1,
                   compile_alone: bool = False, convert: Callable[[Any, Scene, list], Sequence[Any]] | None = None,
                   progress: Callable[[int], None] | None = None) -> Iterator:
  """Per-scene outputs of `run(params, scenes, keys, table)` (`make_rollout_fn`) over `items`, in their order.

  items: (numpy Scene, id) pairs, drawn lazily: the next batch is read while earlier ones run.
  batch: scenes per call (with `mesh`, a multiple of its local devices); the last batch is padded
    with empty scenes (`empty_scene_like`), whose outputs are dropped.
  buckets: agent-axis sizes; each batch is cut to the smallest that holds its real agents (one
    compile per bucket). None: the scenes' own agent axis.
  mesh: scenes and keys placed split over its first axis (`make_array_from_process_local_data`);
    None: passed as numpy (the program's own in_shardings place them).
  threads: batches in flight at once. compile_alone: each bucket's first batch runs alone.
  convert(out, scenes, ids): one result per scene from the numpy RolloutOutput and Scene batches
    with the padding dropped (runs in the worker thread); default `scene_slices`.
  progress(n): after each batch in order, with its number of real scenes.
  """
  if batch < 1 or threads < 1:
    raise ValueError(f"batch={batch} and threads={threads} must be >= 1")
  if mesh is not None and batch % len(mesh.local_devices):
    raise ValueError(f"batch={batch} is not a multiple of the mesh's {len(mesh.local_devices)} local devices")
  convert = convert or scene_slices
  sharding = None if mesh is None else NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))

  def one(job):
    chunk, bucket = job
    n = len(chunk)
    scenes = [s for s, _ in chunk]
    host = stack_scenes(scenes + [empty_scene_like(scenes[0])] * (batch - n))
    if bucket is not None:
      host = cut_agents(host, bucket)
    dev = host
    if sharding is not None:
      dev = jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), host)
    out = jax.device_get(run(params, dev, scene_keys(base_key, dev.scenario_index), table))
    def real(tree):
      return jax.tree.map(lambda a: np.asarray(a)[:n], tree)
    res = list(convert(real(out), real(host), [i for _, i in chunk]))
    if len(res) != n:
      raise ValueError(f"convert returned {len(res)} results for {n} scenes")
    return res

  def jobs():
    for chunk in _chunks(items, batch):
      yield chunk, (None if buckets is None else pick_bucket(buckets, [s for s, _ in chunk]))

  seen = set()

  def first_of_bucket(job):
    new = compile_alone and job[1] not in seen
    seen.add(job[1])
    return new

  def drive():  # a generator of its own, so that the checks above raise at the call
    for res in in_order(one, jobs(), threads, first_of_bucket, name="rollout"):
      if progress is not None:
        progress(len(res))
      yield from res

  return drive()
