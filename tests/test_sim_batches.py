"""sim.driver.map_batches: chunks in order, the last one padded, several at once in threads; and
threaded rollout batches (the demo's evaluations) equal sequential ones bit for bit."""
from __future__ import annotations

import threading

import jax
import numpy as np
import pytest

from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.demo import pipeline as pl
from decompgail_jax.models import testing as fixtures
from decompgail_jax.sim.driver import map_batches


def test_chunks_in_order_padded_and_dropped():
  seen = []

  def fn(chunk):
    seen.append(list(chunk))
    return [10 * x for x in chunk]

  assert map_batches(fn, [1, 2, 3, 4, 5], 2) == [10, 20, 30, 40, 50]
  assert seen == [[1, 2], [3, 4], [5, 5]]  # one shape for every call: the last chunk padded
  assert map_batches(fn, [1, 2, 3, 4, 5], 2, threads=2) == [10, 20, 30, 40, 50]
  with pytest.raises(ValueError, match="2 results for a chunk of 3"):
    map_batches(lambda chunk: chunk[:2], [1, 2, 3], 3)
  with pytest.raises(ValueError, match="threads=0"):
    map_batches(fn, [1], 1, threads=0)


def test_threads_run_chunks_at_once():
  def run(threads, timeout):
    both = threading.Barrier(2, timeout=timeout)  # passes only if two chunks run at the same time

    def fn(chunk):
      both.wait()
      return [threading.current_thread().name] * len(chunk)

    return map_batches(fn, [0, 1], 1, threads)

  names = run(2, 30)
  assert len(set(names)) == 2 and all(n.startswith("batches") for n in names)
  with pytest.raises(threading.BrokenBarrierError):
    run(1, 1)  # one after another: the barrier never fills (so the test can fail)


def test_threaded_rollout_batches_equal_sequential():
  table = fixtures.kinematic_table(64, seed=3)
  rng = np.random.default_rng(0)
  scenes = [dummy_scene(rng, 8, 32, num_real_agents=6).replace(scenario_index=np.int32(100 + i)) for i in range(3)]
  model, params = fixtures.init_policy(fixtures.model_cfg("nano", vocab_size=64, num_agent_layers=1, num_map_layers=1,
                                                          num_freq_bands=8), table, scenes[0])
  runs = {t: pl.policy_rollouts(model, params, table, scenes, 2, 7, batch=1, fast_compile=True, threads=t)
          for t in (1, 2)}
  assert len(runs[2]) == 3
  for a, b in zip(runs[1], runs[2]):
    for f in ("x", "y", "z", "heading"):
      np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
  assert np.abs(np.asarray(runs[2][0].x) - np.asarray(runs[2][1].x)).max() > 1e-3  # scenes differ
  jax.clear_caches()
