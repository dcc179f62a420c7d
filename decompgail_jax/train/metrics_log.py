"""Observability outside compiled code: JSONL + TensorBoard scalars, a tqdm bar with ETA, timed sections.

JSONL lines (`<workdir>/metrics.jsonl`) are flat dicts with `step` (optimizer updates), `time`
(unix seconds) and the logged scalars. BC writes, on train lines: loss, accuracy, topk_accuracy,
lr, grad_norm, steps_per_sec, data_wait_s, step_s, checkpoint_s (sections: seconds per step,
averaged over the log window); on eval lines: val_loss, val_accuracy, val_topk_accuracy.
Only process 0 writes.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
from typing import Any, Iterator, Mapping

import jax
import tqdm

METRICS_FILE = "metrics.jsonl"
TB_SUBDIR = "tb"


class SectionTimer:
  """Accumulates wall time per named section (`with timer.section("data"): ...`)."""

  def __init__(self):
    self._totals: dict[str, float] = {}
    self._start = time.perf_counter()

  @contextlib.contextmanager
  def section(self, name: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
      yield
    finally:
      self._totals[name] = self._totals.get(name, 0.0) + time.perf_counter() - t0

  def reset(self) -> tuple[dict[str, float], float]:
    """Returns (seconds per section, elapsed seconds) since the last reset, and restarts."""
    now = time.perf_counter()
    totals, elapsed = self._totals, now - self._start
    self._totals, self._start = {}, now
    return totals, elapsed


def _truncate_jsonl(path: str, max_step: int) -> None:
  """Drops lines logged after `max_step` by a run that died before its next checkpoint (atomic)."""
  if not os.path.isfile(path):
    return
  keep = []
  with open(path) as f:
    for line in f:
      try:
        if json.loads(line).get("step", 0) <= max_step:
          keep.append(line if line.endswith("\n") else line + "\n")
      except ValueError:
        continue
  tmp = f"{path}.tmp.{os.getpid()}"
  with open(tmp, "w") as f:
    f.writelines(keep)
  os.replace(tmp, path)


def read_jsonl(path: str) -> list[dict]:
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def _scalar(v: Any) -> Any:
  if isinstance(v, (bool, int, str)) or v is None:
    return v
  f = float(v)
  return f if math.isfinite(f) else str(f)


class MetricsLogger:
  """JSONL + TensorBoard + progress bar for one run; resumable (lines after the resume step go)."""

  def __init__(self, workdir: str, total_steps: int, initial_step: int = 0, *, tensorboard: bool = True,
               progress: bool = True, desc: str = "train", enabled: bool | None = None):
    self.enabled = jax.process_index() == 0 if enabled is None else enabled
    self.path = os.path.join(workdir, METRICS_FILE)
    self._tb = None
    self._bar = None
    if not self.enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    _truncate_jsonl(self.path, initial_step)
    self._file = open(self.path, "a")
    if tensorboard:
      from tensorboardX import SummaryWriter  # local: only the writing process needs it
      self._tb = SummaryWriter(logdir=os.path.join(workdir, TB_SUBDIR), purge_step=initial_step or None)
    if progress:
      self._bar = tqdm.tqdm(total=total_steps, initial=initial_step, desc=desc, file=sys.stderr,
                            dynamic_ncols=True, smoothing=0.1, mininterval=1.0)

  def write(self, step: int, metrics: Mapping[str, Any]) -> None:
    if not self.enabled:
      return
    record = {"step": int(step), "time": round(time.time(), 3)}
    record.update({k: _scalar(v) for k, v in metrics.items()})
    self._file.write(json.dumps(record) + "\n")
    self._file.flush()
    if self._tb is not None:
      for k, v in record.items():
        if k not in ("step", "time") and isinstance(v, (int, float)) and not isinstance(v, bool):
          self._tb.add_scalar(k, v, global_step=int(step))
    if self._bar is not None and "loss" in record:
      self._bar.set_postfix(loss=f"{record['loss']:.4g}" if isinstance(record["loss"], float) else record["loss"],
                            refresh=False)

  def advance(self, n: int = 1) -> None:
    if self._bar is not None:
      self._bar.update(n)

  def message(self, text: str) -> None:
    if self.enabled:
      (self._bar.write if self._bar is not None else print)(text, file=sys.stderr)

  def close(self) -> None:
    if not self.enabled:
      return
    if self._bar is not None:
      self._bar.close()
    if self._tb is not None:
      self._tb.flush()
      self._tb.close()
    self._file.close()
