"""sim.driver.rollout_scenes: input order with threads, padding dropped, the smallest fitting agent
bucket, per-scene keys, and a real policy's rollouts independent of the batching."""
from __future__ import annotations

import threading
import time

import jax
import numpy as np
import pytest

from decompgail_jax.data.loader import data_mesh
from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.models import testing
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.sim.driver import in_order, pick_bucket, rollout_scenes
from decompgail_jax.sim.rollout import make_rollout_fn, scene_keys
from decompgail_jax.xla_options import FAST_COMPILE


def _scenes(n, agents=8, real=(3,)):
  rng = np.random.default_rng(0)
  return [dummy_scene(rng, agents, 16, num_real_agents=real[i % len(real)]).replace(scenario_index=np.int32(50 + i))
          for i in range(n)]


class FakeRun:
  """A stand-in for a rollout program: records each call's shapes, returns the inputs it saw."""

  def __init__(self, delay=None):
    self.calls, self.delay, self.lock = [], delay, threading.Lock()

  def __call__(self, params, scenes, keys, table):
    idx = np.asarray(scenes.scenario_index)
    with self.lock:
      self.calls.append((idx.tolist(), scenes.agent_mask.shape))
    if self.delay is not None:
      time.sleep(self.delay(idx))
    return {"index": idx, "key": jax.random.key_data(keys), "mask": np.asarray(scenes.agent_mask)}


def test_order_kept_with_threads_and_padding_dropped():
  scenes = _scenes(7)
  run = FakeRun(delay=lambda idx: 0.3 if idx[0] == 50 else 0.0)  # the first batch finishes last
  done = []
  items = [(s, f"id{i}") for i, s in enumerate(scenes)]
  outs = list(rollout_scenes(run, None, None, items, 2, jax.random.key(0), threads=3, progress=done.append))
  assert [int(o["index"]) for o in outs] == list(range(50, 57))
  assert done == [2, 2, 2, 1]
  assert sorted(c[0] for c in run.calls)[-1] == [56, -1]  # the last batch padded with an empty scene ...
  assert all(c[1] == (2, 8) for c in run.calls)  # ... to the one batch shape
  seen = []

  def convert(out, sc, ids):  # the batches without their padding
    seen.append((list(ids), out["index"].tolist(), sc.scenario_index.tolist()))
    return list(ids)

  ids = list(rollout_scenes(run, None, None, items, 3, jax.random.key(0), threads=2, convert=convert))
  assert ids == [f"id{i}" for i in range(7)]
  assert sorted(seen) == [(["id0", "id1", "id2"], [50, 51, 52], [50, 51, 52]),
                          (["id3", "id4", "id5"], [53, 54, 55], [53, 54, 55]), (["id6"], [56], [56])]


def test_in_order_runs_jobs_at_once_and_alone():
  both = threading.Barrier(2, timeout=30)  # passes only if two jobs run at the same time
  assert list(in_order(lambda j: (both.wait(), j)[1], [0, 1], threads=2)) == [0, 1]
  running, peak = [0], [0]
  lock = threading.Lock()

  def job(j):
    with lock:
      running[0] += 1
      peak[0] = max(peak[0], running[0])
    time.sleep(0.05)
    with lock:
      running[0] -= 1
    return j

  assert list(in_order(job, range(6), threads=3, alone=lambda j: True)) == list(range(6))
  assert peak[0] == 1
  with pytest.raises(ValueError, match="threads=0"):
    list(in_order(job, [0], threads=0))


def test_buckets_pick_the_smallest_fitting_size():
  scenes = _scenes(4, agents=40, real=(3, 10, 20, 33))
  assert [pick_bucket((4, 16, 32, 40), [s]) for s in scenes] == [4, 16, 32, 40]
  assert pick_bucket((32, 4, 16), scenes[:2]) == 16  # the batch's largest scene decides; any order
  with pytest.raises(ValueError, match="holds 33 agents"):
    pick_bucket((4, 16), scenes)
  run = FakeRun()
  outs = list(rollout_scenes(run, None, None, [(s, i) for i, s in enumerate(scenes)], 1, jax.random.key(0),
                             buckets=(4, 16, 32, 40), threads=2, compile_alone=True))
  assert [c[1] for c in sorted(run.calls)] == [(1, 4), (1, 16), (1, 32), (1, 40)]
  assert [o["mask"].shape for o in outs] == [(4,), (16,), (32,), (40,)]
  assert [int(o["mask"].sum()) for o in outs] == [3, 10, 20, 33]  # every real agent kept


def test_keys_are_per_scene_and_placed_on_the_mesh():
  scenes = _scenes(5)
  base = jax.random.key(4)
  want = np.asarray(jax.random.key_data(scene_keys(base, np.arange(50, 55))))
  n = jax.device_count()
  for batch, mesh in ((1, None), (3, None), (n, data_mesh())):
    outs = list(rollout_scenes(FakeRun(), None, None, [(s, i) for i, s in enumerate(scenes)], batch, base, mesh=mesh))
    np.testing.assert_array_equal(np.stack([o["key"] for o in outs]), want)
  if n > 1:
    with pytest.raises(ValueError, match="multiple of the mesh"):
      next(rollout_scenes(FakeRun(), None, None, [(scenes[0], 0)], n + 1, base, mesh=data_mesh()))


def test_policy_rollouts_do_not_depend_on_batching():
  table = testing.kinematic_table(64, seed=3)
  scenes = _scenes(3, agents=8, real=(6, 4))
  model, params = testing.init_policy(testing.model_cfg("nano", vocab_size=64, num_agent_layers=1, num_map_layers=1,
                                                        num_freq_bands=8), table, scenes[0])
  run = make_rollout_fn(model, RolloutConfig(num_rollouts=2), compiler_options=FAST_COMPILE)
  items = [(s, i) for i, s in enumerate(scenes)]
  key = jax.random.key(7)
  ref = list(rollout_scenes(run, params, table, items, 1, key))
  for batch, threads in ((2, 1), (1, 2)):
    outs = list(rollout_scenes(run, params, table, items, batch, key, threads=threads))
    for a, b in zip(ref, outs, strict=True):
      for f in ("x", "y", "heading_10hz", "idx", "agent_valid"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{f} batch={batch} threads={threads}")
  assert np.abs(ref[0].x - ref[1].x).max() > 1e-3  # the scenes differ
  jax.clear_caches()
