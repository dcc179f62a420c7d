"""One job per folder: an `flock` on DIR/.lock, held while a training, preprocess job or demo writes DIR.

The OS drops an flock when its holder dies (even by kill -9), so a stale lock is simply taken over;
the file only says who holds it (pid, host, start time) for the refusal. Locks are per folder
(runs/demo and runs/demo/bc do not conflict) and re-entrant within one process.

  with workdir_lock.locked(workdir):
    ...  # another process locking workdir gets WorkdirBusyError (one line, exit 2 from bin/)
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import threading
import time
from typing import Iterator

from decompgail_jax.errors import UserError

LOCK_NAME = ".lock"

_held: dict[str, list] = {}  # realpath of the folder -> [fd, depth]: this process's locks
_mutex = threading.Lock()


class WorkdirBusyError(UserError):
  """Another live process holds the folder's lock."""


def holder(path: str) -> str:
  """Who holds (or last held) the lock of folder `path`, as recorded in DIR/.lock ('' if unknown)."""
  try:
    with open(os.path.join(path, LOCK_NAME)) as f:
      return " ".join(f.read().split())
  except OSError:
    return ""


def _acquire(path: str) -> int:
  os.makedirs(path, exist_ok=True)
  # No O_TRUNC: the holder's record must survive until we own the lock.
  fd = os.open(os.path.join(path, LOCK_NAME), os.O_RDWR | os.O_CREAT, 0o644)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    os.close(fd)
    who = holder(path) or "another process"
    raise WorkdirBusyError(f"{path}: in use by {who}; wait for it or stop it") from None
  except BaseException:
    os.close(fd)
    raise
  started = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime())
  record = f"pid {os.getpid()} on host {socket.gethostname()} (started {started})\n".encode()
  os.ftruncate(fd, 0)
  os.pwrite(fd, record, 0)
  return fd


@contextlib.contextmanager
def locked(path: str, enabled: bool = True) -> Iterator[None]:
  """Holds folder `path`'s lock (creating the folder) for the block; raises WorkdirBusyError when a
  live process holds it. `enabled=False` is a no-op (e.g. on all but the first of many JAX processes,
  which share one workdir)."""
  if not enabled:
    yield
    return
  key = os.path.realpath(path)
  with _mutex:
    entry = _held.get(key)
    if entry is not None:
      entry[1] += 1
    else:
      _held[key] = [_acquire(path), 1]
  try:
    yield
  finally:
    with _mutex:
      entry = _held[key]
      entry[1] -= 1
      if entry[1] == 0:
        del _held[key]
        os.close(entry[0])  # closing the last descriptor releases the flock
