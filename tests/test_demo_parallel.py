"""The demo's concurrency (configs/demo.py: parallel): jobs in threads keep their order, really run
at once, and stop together on the first failure; threaded rollout batches equal sequential ones."""
from __future__ import annotations

import threading
import time

import jax
import numpy as np
import pytest

from decompgail_jax.cli.demo import _run_jobs
from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.demo import pipeline as pl
from decompgail_jax.sim import fixtures


def test_jobs_run_at_once_and_return_in_order():
  names = []

  def job(i, both):  # jobs 0 and 1 pass `both` only if they run at the same time
    def task(stop=None):
      names.append(threading.current_thread().name)
      if i < 2:
        both.wait()
      return i * 10
    return task

  both = threading.Barrier(2, timeout=30)
  assert _run_jobs([job(0, both), job(1, both), job(2, both)], 2) == [0, 10, 20]
  assert all(n.startswith("job") for n in names)
  assert _run_jobs([job(5, both)], 2) == [50]  # one job: the caller's thread
  both = threading.Barrier(2, timeout=1)
  with pytest.raises(threading.BrokenBarrierError):
    _run_jobs([job(0, both), job(1, both)], 1)  # one at a time: the barrier never fills (so the test can fail)


def test_first_failure_stops_the_other_jobs():
  seen = {}

  def failing(stop=None):
    time.sleep(0.2)
    raise ValueError("job 0 failed")

  def fine_tune(stop=None):
    t0 = time.time()
    while stop.received is None and time.time() - t0 < 30:  # a fine-tune checks its stop flag each iteration
      time.sleep(0.01)
    seen["stop"] = stop.received
    raise RuntimeError("stopped")

  with pytest.raises(ValueError, match="job 0 failed"):
    _run_jobs([failing, fine_tune], 2)
  assert seen["stop"] is not None


def test_threaded_rollout_batches_equal_sequential():
  table = fixtures.kinematic_table(64, seed=3)
  rng = np.random.default_rng(0)
  scenes = []
  for i in range(3):
    s = dummy_scene(rng, 8, 32, num_real_agents=6)
    scenes.append(s.replace(scenario_index=np.int32(100 + i)))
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
