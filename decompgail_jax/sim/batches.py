"""Scenes through a fixed-batch program, a few batches at a time.

One XLA:CPU program runs its ops one after another and leaves part of the cores idle, so two
rollout batches in two threads finish sooner than one after the other (on 2 cores in 0.67 of the
time: `bin/benchmark rollout_threads`, README). Training steps gain little that way.

  per_scene = map_batches(lambda chunk: run(stack(chunk)), scenes, batch=2, threads=2)
"""
from __future__ import annotations

import concurrent.futures
from typing import Any, Callable, Sequence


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
  with concurrent.futures.ThreadPoolExecutor(min(threads, len(starts)), thread_name_prefix="batches") as pool:
    return [r for part in pool.map(one, starts) for r in part]
