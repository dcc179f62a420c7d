"""compile_ahead: programs compiled from abstract inputs (in threads) serve the later concrete calls
without compiling again; the background runner keeps order and survives a failing job."""
import logging
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ml_collections

from decompgail_jax import compile_ahead
from decompgail_jax.data.loader import stack_scenes
from decompgail_jax.data.scene import abstract_scene, dummy_scene


@pytest.fixture
def compiles():
  """(jit name, thread name) of every backend compile while the test runs."""
  seen, on = [], [True]

  def listener(event, duration, fun_name=None, **kw):
    if on[0] and event == "/jax/core/compile/backend_compile_duration":
      seen.append((fun_name, threading.current_thread().name))

  jax.monitoring.register_event_duration_secs_listener(listener)
  yield seen
  on[0] = False


def _programs():
  # Fresh functions per test (jit caches are per function), two different programs.
  def ahead_a(x, y):
    return jnp.tanh(x @ y).sum(0)

  def ahead_b(x):
    return {"m": jnp.cumsum(x, 1), "n": x.max()}
  return jax.jit(ahead_a), jax.jit(ahead_b)


def test_compile_all_serves_the_later_calls(compiles):
  fa, fb = _programs()
  x = jax.ShapeDtypeStruct((5, 3), jnp.float32)
  lowered = {"a": fa.trace(x, jax.ShapeDtypeStruct((3, 4), jnp.float32)).lower(), "b": fb.trace(x).lower()}
  secs = compile_ahead.compile_all(lowered, workers=2)
  assert sorted(secs) == ["a", "b"] and all(v >= 0 for v in secs.values())
  assert sorted(n for n, _ in compiles) == ["jit(ahead_a)", "jit(ahead_b)"]
  # Both compiled on the pool's threads, not this one.
  assert all(t.startswith("compile") for _, t in compiles)
  xa, ya = np.ones((5, 3), np.float32), np.full((3, 4), 0.5, np.float32)
  np.testing.assert_allclose(fa(xa, ya), np.tanh(xa @ ya).sum(0), rtol=1e-6)
  np.testing.assert_allclose(fb(xa)["m"], np.cumsum(xa, 1))
  assert len(compiles) == 2, compiles  # the calls compiled nothing
  fb(np.ones((6, 3), np.float32))  # another shape is another program (so the count above can fail)
  assert len(compiles) == 3


def test_compile_all_raises_a_program_error():
  class Broken:
    def compile(self):
      raise ValueError("no")
  with pytest.raises(ValueError, match="no"):
    compile_ahead.compile_all({"ok": _programs()[1].trace(jax.ShapeDtypeStruct((2, 2), jnp.float32)).lower(),
                               "bad": Broken()}, workers=2)


def test_background_runs_jobs_in_order_and_survives_a_failure(caplog, compiles):
  fa, fb = _programs()
  order = []
  gate = threading.Event()

  def first():
    gate.wait(10)
    order.append("first")
    fb.trace(jax.ShapeDtypeStruct((4, 4), jnp.float32)).lower().compile()

  def failing():
    order.append("failing")
    raise RuntimeError("boom")

  with compile_ahead.Background() as bg:
    bg.submit("first", first)
    bg.submit("failing", failing)
    bg.submit("first", lambda: order.append("again"))  # a name is submitted once
    assert bg.wait("never submitted") == 0.0
    gate.set()
    bg.wait("first")
    assert order == ["first"] or order == ["first", "failing"]
    with caplog.at_level(logging.WARNING, logger="decompgail_jax.compile_ahead"):
      bg.wait("failing")
    assert "compiling failing ahead failed (RuntimeError: boom)" in caplog.text
  assert order == ["first", "failing"]
  assert [n for n, _ in compiles] == ["jit(ahead_b)"]
  fb(np.zeros((4, 4), np.float32))
  assert len(compiles) == 1  # compiled in the background thread, used here
  assert "first" in bg.seconds and "failing" not in bg.seconds


def test_background_close_drops_jobs_not_started():
  gate = threading.Event()
  ran = []
  bg = compile_ahead.Background()
  bg.submit("slow", lambda: (gate.wait(10), ran.append("slow")))
  bg.submit("later", lambda: ran.append("later"))
  threading.Timer(0.2, gate.set).start()
  bg.close()
  assert ran == ["slow"]


def test_default_workers_is_positive():
  assert 1 <= compile_ahead.default_workers() <= 4


def test_abstract_scene_matches_stacked_scenes():
  # What the demo and gail.precompile compile for must be what the loader stacks: same tree,
  # shapes and dtypes, or the first real call compiles again.
  d = ml_collections.ConfigDict(dict(max_agents=6, max_map_tokens=20, max_edge_points=8, max_lane_points=12,
                                     max_signal_lanes=2, num_steps=91))
  rng = np.random.default_rng(0)
  real = stack_scenes([dummy_scene(rng, max_agents=6, max_map_tokens=20, max_edge_points=8, max_lane_points=12)
                       for _ in range(3)])
  ab = abstract_scene(d, 3)
  got = jax.tree_util.tree_flatten_with_path(ab)[0]
  want = jax.tree_util.tree_flatten_with_path(real)[0]
  assert [p for p, _ in got] == [p for p, _ in want]
  for (path, a), (_, r) in zip(got, want):
    assert a.shape == r.shape and a.dtype == r.dtype, (jax.tree_util.keystr(path), a, r.shape, r.dtype)
  assert abstract_scene(d).agent_xyz.shape == (6, 91, 3)
