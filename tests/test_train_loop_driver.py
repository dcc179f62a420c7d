"""The shared loop driver (`train.loop`) on a counting step: which steps log, evaluate and checkpoint,
stop signals, the non-finite guard. No model, no compile: the state is {"step": steps done}."""
import dataclasses
import math
import signal

import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.train import checkpointing, loop, metrics_log

from test_train_loop import StopAt  # bc.StopSignals is loop.StopSignals

WORDING = loop.Wording(name="toy", unit="step", diverged_at=lambda s, i: f"step {s} (record {i})",
                       diverged_hint="lower the toy rate")


@dataclasses.dataclass
class Counter:
  """Step n (1-based) returns `per_step` records {"loss": n, "i": i}; loss NaN at `nan_at` = (step, i)."""
  per_step: int = 1
  nan_at: tuple = (-1, -1)
  finite_keys = ("loss", "grad_norm")  # grad_norm absent: checked only where present
  wording = WORDING
  calls: list = dataclasses.field(default_factory=list)

  def step(self, state, step, timer):
    assert int(state["step"]) == step
    self.calls.append(step)
    n = step + 1
    recs = [{"loss": math.nan if (n, i) == self.nan_at else float(n), "i": i} for i in range(self.per_step)]
    return {"step": jnp.int32(n)}, recs

  def evaluate(self, state, step):
    return {"eval/x": float(step) * 10}

  def summarize(self, records, step, sections, elapsed):
    return {"loss": float(np.mean([r["loss"] for r in records])), "n": len(records)}


class FakeCkpt:
  """The slice of `Checkpointer` the driver uses; remembers every save."""
  directory = "/nowhere/checkpoints"

  def __init__(self):
    self.saved, self.waited = [], False

  def save(self, step, state, metrics=None):
    assert int(state["step"]) == step
    self.saved.append((step, metrics))

  def latest_step(self):
    return self.saved[-1][0] if self.saved else None

  def wait(self):
    self.waited = True


def _run(tmp_path, cadence, hooks=None, start=0, stop=None, ckpt=None):
  hooks = Counter() if hooks is None else hooks
  ckpt = FakeCkpt() if ckpt is None else ckpt
  logs = loop.LogSettings(str(tmp_path), tensorboard=False, progress=False)
  res = loop.run(hooks, {"step": jnp.int32(start)}, start, cadence, ckpt, logs, stop)
  lines = [{k: v for k, v in r.items() if k != "time"} for r in metrics_log.read_jsonl(str(tmp_path / "metrics.jsonl"))]
  return res, ckpt, lines


def test_plan_table():
  c = loop.Cadence(num_steps=12, log_every=3, checkpoint_every=5, eval_every=4, end=10)
  rows = {s: c.plan(s, stop=False) for s in range(1, 11)}
  assert [s for s, p in rows.items() if p.log] == [3, 6, 9]
  assert [s for s, p in rows.items() if p.evaluate] == [4, 8]
  assert [s for s, p in rows.items() if p.checkpoint] == [4, 5, 8, 10]  # eval steps, every 5, the call's end
  assert [s for s, p in rows.items() if p.fetch] == [3, 4, 5, 6, 8, 9, 10]
  assert not any(p.stop for p in rows.values())
  final = loop.Cadence(num_steps=12, log_every=5, checkpoint_every=5, eval_every=5).plan(12, stop=False)
  assert final.log and final.evaluate and final.checkpoint
  stopped = c.plan(7, stop=True)
  assert stopped.stop and stopped.log and stopped.checkpoint and not stopped.evaluate
  assert [s for s in range(1, 11) if dataclasses.replace(c, fetch_every_step=True).plan(s, False).fetch] == list(range(1, 11))
  assert not any(loop.Cadence(num_steps=12, log_every=3, checkpoint_every=5).plan(s, False).evaluate for s in range(1, 13))


def test_cadence_of_a_whole_run(tmp_path):
  res, ckpt, lines = _run(tmp_path, loop.Cadence(num_steps=7, log_every=3, checkpoint_every=5, eval_every=4))
  # Evaluation lines come before the step's log line; the last step logs, evaluates and checkpoints.
  assert lines == [{"step": 3, "loss": 2.0, "n": 3}, {"step": 4, "eval/x": 40.0}, {"step": 6, "loss": 5.0, "n": 3},
                   {"step": 7, "eval/x": 70.0}, {"step": 7, "loss": 7.0, "n": 1}]
  assert ckpt.saved == [(4, {"eval/x": 40.0}), (5, None), (7, {"eval/x": 70.0})]
  assert ckpt.waited
  assert res.step == 7 and int(res.state["step"]) == 7 and res.stopped_by is None
  assert res.last_metrics == {"loss": 7.0, "n": 1, "eval/x": 70.0}


def test_resumed_call_with_an_end_checkpoints_there(tmp_path):
  (tmp_path / "metrics.jsonl").write_text('{"step": 2, "loss": 1.5}\n{"step": 5, "loss": 9.0}\n')
  hooks = Counter(per_step=2)
  res, ckpt, lines = _run(tmp_path, loop.Cadence(num_steps=10, log_every=4, checkpoint_every=3, end=5),
                          hooks=hooks, start=2)
  assert hooks.calls == [2, 3, 4]
  # Lines after the resumed step are dropped; the call's end (5) checkpoints but, not being the
  # run's last step, does not log.
  assert lines == [{"step": 2, "loss": 1.5}, {"step": 4, "loss": 3.5, "n": 4}]
  assert [s for s, _ in ckpt.saved] == [3, 5]
  assert res.step == 5 and res.stopped_by is None


def test_stop_signal_checkpoints_and_logs_that_step(tmp_path, capsys):
  res, ckpt, lines = _run(tmp_path, loop.Cadence(num_steps=100, log_every=10, checkpoint_every=10, eval_every=50),
                          stop=StopAt(3))
  assert res.stopped_by == signal.SIGTERM and res.step == 3
  assert ckpt.saved == [(3, None)]
  assert lines == [{"step": 3, "loss": 2.0, "n": 3}]
  assert "toy: stopped by signal 15 at step 3; checkpoint saved in /nowhere/checkpoints" in capsys.readouterr().err


@pytest.mark.parametrize("every_step", [False, True])
def test_non_finite_raises_and_saves_nothing_after_the_last_good_step(tmp_path, every_step):
  ckpt = checkpointing.Checkpointer(str(tmp_path), keep=10, keep_best=0, async_save=False)
  hooks = Counter(per_step=2, nan_at=(3, 1))
  cadence = loop.Cadence(num_steps=8, log_every=4, checkpoint_every=2, fetch_every_step=every_step)
  with pytest.raises(loop.TrainingDivergedError) as e:
    _run(tmp_path, cadence, hooks=hooks, ckpt=ckpt)
  assert str(e.value) == (f"non-finite loss=nan at step 3 (record 1); stopped without saving; last good checkpoint: "
                          f"step 2 in {ckpt.directory} (lower the toy rate)")
  # Fetched at the next flush: step 4 (checkpoint step), or at once with fetch_every_step.
  assert hooks.calls == ([0, 1, 2] if every_step else [0, 1, 2, 3])
  assert ckpt.all_steps() == [2]
  ckpt.close()
  assert metrics_log.read_jsonl(str(tmp_path / "metrics.jsonl")) == []


def test_non_finite_before_any_checkpoint(tmp_path):
  with pytest.raises(loop.TrainingDivergedError, match=r"^non-finite loss=nan at step 1 \(record 0\); stopped "
                     r"without saving; no checkpoint was saved yet \(lower the toy rate\)$"):
    _run(tmp_path, loop.Cadence(num_steps=4, log_every=1, checkpoint_every=4), hooks=Counter(nan_at=(1, 0)))


def test_device_records_reach_summarize_as_host_values(tmp_path):
  @dataclasses.dataclass
  class OnDevice(Counter):
    def step(self, state, step, timer):
      state, recs = super().step(state, step, timer)
      return state, [{k: jnp.float32(v) for k, v in r.items()} for r in recs]

    def summarize(self, records, step, sections, elapsed):
      assert all(isinstance(r["loss"], np.ndarray) for r in records)
      return super().summarize(records, step, sections, elapsed)

  _, _, lines = _run(tmp_path, loop.Cadence(num_steps=4, log_every=2, checkpoint_every=4), hooks=OnDevice())
  assert [(r["step"], r["loss"]) for r in lines] == [(2, 1.5), (4, 3.5)]
