"""The training-loop driver BC and GAIL share: cadence, stop signals, the non-finite guard, logging.

`run(hooks, state, step, cadence, ckpt, log)` calls `hooks.step` until `cadence.last` and after
each step decides, by `Cadence.plan`, whether to fetch the step's metrics to the host (checked
for non-finite values), evaluate, checkpoint, log or stop. Steps count whatever the trainer
counts (BC: optimizer updates, GAIL: iterations); `step` is the number done, so the n-th call of
`hooks.step` gets n - 1 and everything after it is reported at step n.

Per step, in this order: `hooks.step`, progress bar, stop request; then, at a flush (log or
checkpoint step, or every step with `Cadence.fetch_every_step`): the metrics since the last
flush fetched and checked (non-finite: `TrainingDivergedError`, nothing saved), evaluation
(its line written first), checkpoint (with the evaluation metrics), the log line, and on a stop
request a message and the return. The run ends with `ckpt.wait()`.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import threading
from typing import Any, Callable, Generic, Protocol, Sequence, TypeVar

import jax
import numpy as np
from jax.experimental import multihost_utils

from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing, metrics_log

State = TypeVar("State")


class TrainingDivergedError(UserError):
  """A non-finite loss or gradient norm: training stops, nothing is saved after the last good step."""


class StopSignals:
  """SIGTERM / SIGINT set a flag; the loop saves a checkpoint at the next step and returns.

  A second SIGINT raises KeyboardInterrupt at once. Handlers are installed only from the main thread.
  """

  def __init__(self, signals=(signal.SIGTERM, signal.SIGINT)):
    self.signals = tuple(signals)
    self.received: int | None = None
    self._previous = {}

  def handler(self, signum, frame=None) -> None:
    if self.received is not None and signum == signal.SIGINT:
      raise KeyboardInterrupt
    self.received = signum

  def __enter__(self) -> "StopSignals":
    if threading.current_thread() is threading.main_thread():
      for s in self.signals:
        self._previous[s] = signal.signal(s, self.handler)
    return self

  def __exit__(self, *exc) -> None:
    for s, prev in self._previous.items():
      signal.signal(s, prev)
    self._previous.clear()

  def stop_requested(self) -> bool:
    """Agreed across processes (any process signalled -> all stop at the same step)."""
    flag = self.received is not None
    if jax.process_count() > 1:
      flag = bool(np.any(multihost_utils.process_allgather(np.asarray(flag))))
    return flag


@dataclasses.dataclass(frozen=True)
class Plan:
  """What the loop does after one step (`stop`: checkpoint, log and return)."""
  evaluate: bool
  checkpoint: bool
  log: bool
  fetch: bool
  stop: bool


@dataclasses.dataclass(frozen=True)
class Cadence:
  """When the loop evaluates, checkpoints and logs (steps after the step, 1-based).

  num_steps: the run's length: its last step logs, evaluates and checkpoints. end: this call
  returns after this step, with a checkpoint (None: num_steps). eval_every: 0 never.
  fetch_every_step: bring every step's metrics to the host at once (and check them), not only
  at log and checkpoint steps (which lets the device run ahead).
  """
  num_steps: int
  log_every: int
  checkpoint_every: int
  eval_every: int = 0
  end: int | None = None
  fetch_every_step: bool = False

  @property
  def last(self) -> int:
    """The step this call ends at."""
    return self.num_steps if self.end is None else self.end

  def plan(self, step: int, stop: bool) -> Plan:
    final = step == self.num_steps
    evaluate = self.eval_every > 0 and (step % self.eval_every == 0 or final)
    checkpoint = step % self.checkpoint_every == 0 or step == self.last or evaluate or stop
    log = step % self.log_every == 0 or final or stop
    return Plan(evaluate=evaluate, checkpoint=checkpoint, log=log, fetch=log or checkpoint or self.fetch_every_step,
                stop=stop)


@dataclasses.dataclass(frozen=True)
class Wording:
  """How a trainer's messages name things.

  name: the message prefix ("bc"); unit: a step's name in the stop message ("update");
  diverged_at(step, i): where record i of `step`'s records diverged ("update 5 (micro step 8)");
  diverged_hint: what to try; no_checkpoint / saved: the divergence and stop messages' words for
  "nothing saved yet" and "checkpoint saved in" (kept as each trainer has always written them).
  """
  name: str
  unit: str
  diverged_at: Callable[[int, int], str]
  diverged_hint: str
  no_checkpoint: str = "no checkpoint was saved yet"
  saved: str = "checkpoint saved in"


class Hooks(Protocol[State]):
  """What a trainer supplies to `run`.

  finite_keys: metrics that must stay finite (checked in this order, those present).
  """
  finite_keys: Sequence[str]
  wording: Wording

  def step(self, state: State, step: int, timer: metrics_log.SectionTimer) -> tuple[State, Sequence[Any]]:
    """One step from `step` steps done: the new state and its metric records (dicts of device or
    host scalars, e.g. one per micro step), fetched by the driver at the next flush."""

  def evaluate(self, state: State, step: int) -> dict[str, float]:
    """Evaluation metrics after `step` (written as their own line, stored with the checkpoint)."""

  def summarize(self, records: list[dict], step: int, sections: dict[str, float], elapsed: float) -> dict:
    """The log line of `step` from the host records since the last log line and the timer's
    seconds per section / elapsed seconds over them."""


@dataclasses.dataclass(frozen=True)
class LogSettings:
  """The run's MetricsLogger: metrics.jsonl (+ tb/) in `workdir`, a progress bar named `desc`."""
  workdir: str
  tensorboard: bool = True
  progress: bool = True
  desc: str = "train"


@dataclasses.dataclass(frozen=True)
class LoopEnd(Generic[State]):
  """How `run` ended: the state, steps done, the stopping signal (None: reached `cadence.last`)
  and the last value of every metric logged (evaluation ones included)."""
  state: State
  step: int
  stopped_by: int | None
  last_metrics: dict


def check_finite(fetched: Sequence[Sequence[dict]], first_step: int, keys: Sequence[str], wording: Wording,
                 ckpt: checkpointing.Checkpointer) -> None:
  """Raises TrainingDivergedError at the first record with a non-finite `keys` value.

  fetched[u][i]: host record i of step first_step + u + 1."""
  for u, records in enumerate(fetched):
    for i, m in enumerate(records):
      bad = {k: float(m[k]) for k in keys if k in m and not math.isfinite(float(m[k]))}
      if bad:
        last = ckpt.latest_step()
        where = f"last good checkpoint: step {last} in {ckpt.directory}" if last is not None else wording.no_checkpoint
        raise TrainingDivergedError(
            f"non-finite {', '.join(f'{k}={v}' for k, v in bad.items())} at "
            f"{wording.diverged_at(first_step + u + 1, i)}; stopped without saving; {where} ({wording.diverged_hint})")


def run(hooks: Hooks[State], state: State, step: int, cadence: Cadence, ckpt: checkpointing.Checkpointer,
        log: LogSettings, stop: StopSignals | None = None) -> LoopEnd[State]:
  """Steps `state` from `step` to `cadence.last` (or a stop request); see the module docstring.

  The caller owns `ckpt` (and closes it); the logger is opened and closed here."""
  logger = metrics_log.MetricsLogger(log.workdir, cadence.num_steps, step, tensorboard=log.tensorboard,
                                     progress=log.progress, desc=log.desc)
  timer = metrics_log.SectionTimer()
  window: list = []      # each step's device records since the last fetch
  window_start = step    # steps done before the window
  host: list = []        # fetched records, not yet logged
  last: dict = {}
  stop = StopSignals() if stop is None else stop
  stopped_by = None
  try:
    with stop:
      while step < cadence.last:
        state, records = hooks.step(state, step, timer)
        window.append(records)
        step += 1
        logger.advance()
        plan = cadence.plan(step, stop.stop_requested())
        if not plan.fetch:
          continue
        with timer.section("step"):
          fetched = jax.device_get(window)
        check_finite(fetched, window_start, hooks.finite_keys, hooks.wording, ckpt)
        host.extend(r for recs in fetched for r in recs)
        window, window_start = [], step
        eval_metrics = None
        if plan.evaluate:
          with timer.section("eval"):
            eval_metrics = hooks.evaluate(state, step)
          logger.write(step, eval_metrics)
          last.update(eval_metrics)
        if plan.checkpoint:
          with timer.section("checkpoint"):
            ckpt.save(step, state, metrics=eval_metrics)
        if plan.log and host:
          sections, elapsed = timer.reset()
          line = hooks.summarize(host, step, sections, elapsed)
          logger.write(step, line)
          last.update(line)
          host = []
        if plan.stop:
          stopped_by = stop.received if stop.received is not None else int(signal.SIGTERM)
          w = hooks.wording
          logger.message(f"{w.name}: stopped by signal {stopped_by} at {w.unit} {step}; {w.saved} {ckpt.directory}")
          break
    ckpt.wait()
  finally:
    logger.close()
  return LoopEnd(state=state, step=step, stopped_by=stopped_by, last_metrics=last)
