"""Compiling jitted programs before their first call, several at once.

XLA releases the GIL while it compiles, so programs that do not depend on each other can compile
in parallel threads, and a program compiled in a background thread is ready when the caller gets
to it. That pays where cores would otherwise idle (host cores while an accelerator trains), not where
the compiler and the running programs already keep every core busy (`docs/performance.md`).

`jax.jit(f).trace(*args).lower().compile()` fills the jit's in-memory caches (and the persistent
compilation cache when one is set), so a later call `f(*concrete)` whose arguments have the same
shapes, dtypes and shardings as `args` runs at once. `args` may be concrete arrays or abstract
`jax.ShapeDtypeStruct` trees (nothing runs). A mismatch costs only a compile at the call, never a
wrong result.

  compile_all({"a": lowered_a, "b": lowered_b}, workers=2)      # both at once, here
  bg = Background(); bg.submit("gail", fn); ...; bg.wait("gail")  # in a background thread
"""
from __future__ import annotations

import concurrent.futures
import logging
import os
import time
from typing import Any, Callable, Mapping

_log = logging.getLogger(__name__)


def default_workers() -> int:
  """Compile threads worth running at once on this machine (its CPU count, at most 4)."""
  return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def compile_all(lowered: Mapping[str, Any], workers: int | None = None) -> dict[str, float]:
  """Compiles `jax.stages.Lowered` programs on up to `workers` threads; returns seconds per name.

  An error in one program is raised after all have finished (the first failing one in `lowered`'s order)."""
  workers = default_workers() if workers is None else max(1, int(workers))

  def one(item):
    name, low = item
    t0 = time.perf_counter()
    low.compile()
    return name, time.perf_counter() - t0

  if workers == 1 or len(lowered) <= 1:
    return dict(one(it) for it in lowered.items())
  with concurrent.futures.ThreadPoolExecutor(min(workers, len(lowered)), thread_name_prefix="compile") as pool:
    futures = {name: pool.submit(one, (name, low)) for name, low in lowered.items()}
    concurrent.futures.wait(futures.values())
  return dict(futures[name].result() for name in futures)


class Background:
  """Runs compile jobs (callables) in submission order on `workers` background threads, while the caller goes on.

  `wait(name)` before the first call of a job's programs: it blocks until that job is done, so the
  program is not compiled twice at once. A failed job is logged and forgotten: the real call then
  compiles (and raises) in the caller's thread, with the caller's traceback.
  """

  def __init__(self, workers: int = 1):
    self._pool = concurrent.futures.ThreadPoolExecutor(max(1, int(workers)), thread_name_prefix="compile-ahead")
    self._jobs: dict[str, concurrent.futures.Future] = {}
    self.seconds: dict[str, float] = {}

  def submit(self, name: str, job: Callable[[], Any]) -> None:
    if name in self._jobs:
      return

    def run():
      t0 = time.perf_counter()
      job()
      self.seconds[name] = time.perf_counter() - t0

    self._jobs[name] = self._pool.submit(run)

  def wait(self, name: str) -> float:
    """Blocks until job `name` (if submitted) has finished; returns the seconds waited."""
    fut = self._jobs.get(name)
    if fut is None:
      return 0.0
    t0 = time.perf_counter()
    try:
      fut.result()
    except Exception as e:  # noqa: BLE001 - the real call recompiles and raises with its own traceback
      _log.warning("compiling %s ahead failed (%s: %s); it compiles at its first call instead",
                   name, type(e).__name__, e)
    return time.perf_counter() - t0

  def close(self) -> None:
    """Drops the jobs not started yet and waits for the running one."""
    self._pool.shutdown(wait=True, cancel_futures=True)

  def __enter__(self) -> "Background":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
