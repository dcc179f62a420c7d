"""The BC loop on the toy task: exact resume, NaN guard, SIGTERM save, JSONL keys, tensorboard."""
import os
import signal
import subprocess
import time

import jax
import numpy as np
import pytest

from decompgail_jax.train import bc, checkpointing, mesh as mesh_lib, metrics_log, toy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module", autouse=True)
def compile_cache(tmp_path_factory):
  """A persistent compilation cache for this module: each run of the loop recompiles the same
  programs (fresh jit objects), which the cache turns from seconds into milliseconds."""
  names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
           "jax_persistent_cache_min_entry_size_bytes")
  old = {n: getattr(jax.config, n) for n in names}
  jax.config.update(names[0], str(tmp_path_factory.mktemp("xla_cache")))
  jax.config.update(names[1], 0.0)
  jax.config.update(names[2], 0)
  yield
  for n, v in old.items():
    jax.config.update(n, v)
  try:
    from jax._src import compilation_cache
    compilation_cache.reset_cache()
  except (ImportError, AttributeError):
    pass


def _config(**train):
  cfg = toy.toy_bc_config()
  cfg.train.update({**dict(num_steps=4, log_every=1, eval_every=2, checkpoint_every=2, keep=5), **train})
  return cfg


class StopAt(bc.StopSignals):
  """Delivers SIGTERM (through the real handler) when update `at` completes."""

  def __init__(self, at):
    super().__init__()
    self.at, self.calls = at, 0

  def stop_requested(self):
    self.calls += 1
    if self.calls == self.at:
      self.handler(signal.SIGTERM)
    return super().stop_requested()


def _host(state):
  return jax.device_get((state.step, state.params, state.opt_state, jax.random.key_data(state.key)))


def _assert_bit_identical(a, b):
  fa, ta = jax.tree.flatten(a)
  fb, tb = jax.tree.flatten(b)
  assert ta == tb
  for x, y in zip(fa, fb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


ACCUM = 2  # exercises optax.MultiSteps: the accumulator is part of the resumed state


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
  """4 updates (8 micro steps) uninterrupted on the 8 fake devices."""
  workdir = tmp_path_factory.mktemp("straight")
  return workdir, bc.train_and_evaluate(_config(grad_accum_steps=ACCUM, global_batch=8 * ACCUM), str(workdir))


def test_resume_is_bit_identical(tmp_path, straight_run):
  accum = ACCUM
  cfg = _config(grad_accum_steps=accum, global_batch=8 * accum)
  straight_dir, straight = straight_run
  assert straight.stopped_by is None and straight.update == 4
  first = bc.train_and_evaluate(cfg, str(tmp_path / "resumed"), stop=StopAt(2))
  assert first.stopped_by == signal.SIGTERM and first.update == 2
  second = bc.train_and_evaluate(cfg, str(tmp_path / "resumed"))
  assert second.update == 4
  assert int(second.state.step) == 4 * accum
  _assert_bit_identical(_host(straight.state), _host(second.state))
  # The logs agree too (same losses at the same updates; the resumed run re-logged nothing twice).
  la = [r for r in metrics_log.read_jsonl(str(straight_dir / "metrics.jsonl")) if "loss" in r]
  lb = [r for r in metrics_log.read_jsonl(str(tmp_path / "resumed" / "metrics.jsonl")) if "loss" in r]
  assert [r["step"] for r in la] == [r["step"] for r in lb] == [1, 2, 3, 4]
  assert [r["loss"] for r in la] == [r["loss"] for r in lb]


def test_jsonl_keys_and_tensorboard(straight_run):
  tmp_path, res = straight_run
  rows = metrics_log.read_jsonl(str(tmp_path / "metrics.jsonl"))
  train_rows = [r for r in rows if "loss" in r]
  val_rows = [r for r in rows if "val_loss" in r]
  for key in ("step", "time", "loss", "accuracy", "topk_accuracy", "lr", "grad_norm", "steps_per_sec",
              "data_wait_s", "step_s", "checkpoint_s"):
    assert all(key in r for r in train_rows), key
  assert [r["step"] for r in val_rows] == [2, 4]
  for r in train_rows:
    assert 0.0 <= r["accuracy"] <= r["topk_accuracy"] <= 1.0
    assert r["loss"] > 0 and r["grad_norm"] > 0 and r["steps_per_sec"] > 0 and r["data_wait_s"] >= 0
  # lr at update u is the schedule at u - 1: 5e-4 at the first, decaying after.
  assert train_rows[0]["lr"] == pytest.approx(5e-4) and train_rows[-1]["lr"] < 5e-4
  assert any(n.startswith("events.out.tfevents") for n in os.listdir(tmp_path / "tb"))
  assert res.best_step in (2, 4)


def test_nan_guard_keeps_last_good_checkpoint(tmp_path):
  cfg = _config(num_steps=8, log_every=2, eval_every=0)
  cfg.toy.nan_at_step = 4     # micro step 4 = update 5; flushed (and caught) at update 6
  with pytest.raises(bc.TrainingDivergedError, match=r"non-finite .* at update 5 .*last good checkpoint: step 4"):
    bc.train_and_evaluate(cfg, str(tmp_path), mesh=mesh_lib.make_mesh(jax.devices()[:1]))
  ckpt = checkpointing.Checkpointer(str(tmp_path), read_only=True)
  assert ckpt.all_steps() == [2, 4]
  ckpt.close()
  params = checkpointing.restore_params(str(tmp_path))
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))


def test_cli_sigterm_saves_checkpoint(tmp_path):
  workdir = tmp_path / "run"
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(
      [os.path.join(ROOT, "bin", "train_bc"), "--config", os.path.join(ROOT, "configs", "bc_toy.py"),
       "--workdir", str(workdir), "train.num_steps=1000000", "train.log_every=1", "train.eval_every=0",
       "train.checkpoint_every=1000000", "train.progress=False"],
      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
  log = workdir / "metrics.jsonl"
  deadline = time.monotonic() + 120
  while not (log.exists() and log.stat().st_size > 0) and proc.poll() is None and time.monotonic() < deadline:
    time.sleep(0.2)
  assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=120)
  assert proc.returncode == 128 + signal.SIGTERM, err.decode()[-2000:]
  ckpt = checkpointing.Checkpointer(str(workdir), read_only=True)
  steps = ckpt.all_steps()
  ckpt.close()
  last_logged = metrics_log.read_jsonl(str(log))[-1]["step"]
  assert len(steps) == 1 and steps[0] >= 1 and steps[0] == last_logged


def test_resume_with_other_settings_is_refused_unless_allowed(tmp_path, capsys):
  from decompgail_jax.errors import UserError
  mesh = mesh_lib.make_mesh(jax.devices()[:1])
  work = str(tmp_path / "w")
  assert bc.train_and_evaluate(_config(eval_every=0), work, mesh=mesh, stop=StopAt(2)).update == 2
  with pytest.raises(UserError, match=r"trained with other settings \(train\.learning_rate: 0\.0005 -> 0\.001; "
                                      r"train\.num_steps: 4 -> 6\).*--allow-config-change"):
    bc.train_and_evaluate(_config(eval_every=0, learning_rate=1e-3, num_steps=6), work, mesh=mesh)
  # Operational fields (cadence, progress) may change: the run resumes.
  assert bc.train_and_evaluate(_config(eval_every=0, log_every=2, progress=False), work, mesh=mesh,
                               stop=StopAt(1)).update == 3
  assert "changed settings" not in capsys.readouterr().err
  res = bc.train_and_evaluate(_config(eval_every=0, learning_rate=1e-3), work, mesh=mesh, allow_config_change=True)
  assert res.update == 4
  assert "train_bc: resumed with changed settings: train.learning_rate: 0.0005 -> 0.001" in capsys.readouterr().err
