"""Device facts for the accelerator benchmark: what the device is, its memory (reported by the
allocator where the backend has one: `memory_stats()` is None on CPU), a compiled program's
memory estimate, and whether an error was an out-of-memory."""
from __future__ import annotations

import os
import resource

import jax

GIB = 2 ** 30
OOM_MARKERS = ("RESOURCE_EXHAUSTED", "out of memory", "Out of memory", "OOM")


def memory(device=None) -> dict | None:
  """{"in_use_gib", "peak_gib", "limit_gib"} from the allocator of `device` (default the first local
  one), or None where the backend reports none. The peak is the process's so far."""
  stats = (device or jax.local_devices()[0]).memory_stats()
  if not stats:
    return None
  get = lambda k: round(stats[k] / GIB, 3) if k in stats else None
  return {"in_use_gib": get("bytes_in_use"), "peak_gib": get("peak_bytes_in_use"), "limit_gib": get("bytes_limit")}


def limit_bytes() -> int | None:
  """The allocator's limit on the first local device, or None (CPU)."""
  stats = jax.local_devices()[0].memory_stats() or {}
  return int(stats["bytes_limit"]) if "bytes_limit" in stats else None


def host_peak_gib() -> float:
  return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB, 3)


def describe() -> dict:
  """The machine as the JSON records it."""
  d = jax.local_devices()[0]
  import jaxlib
  return {"platform": d.platform, "device_kind": d.device_kind, "local_devices": jax.local_device_count(),
          "jax": jax.__version__, "jaxlib": getattr(jaxlib, "__version__", "?"),
          "host_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
          "memory": memory(d), "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "mem_fraction": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "")}


def program_gib(compiled) -> dict | None:
  """XLA's memory estimate of a compiled program (arguments, outputs, temporaries, their sum less
  donated aliases), or None where the backend gives none."""
  try:
    m = compiled.memory_analysis()
  except Exception:  # noqa: BLE001 - an estimate only; some backends raise instead of returning None
    return None
  if m is None:
    return None
  total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes
  return {"arguments_gib": round(m.argument_size_in_bytes / GIB, 3), "outputs_gib": round(m.output_size_in_bytes / GIB, 3),
          "temp_gib": round(m.temp_size_in_bytes / GIB, 3), "total_gib": round(total / GIB, 3)}


def is_oom(e: BaseException) -> bool:
  return any(s in str(e) for s in OOM_MARKERS)


def one_line(e: BaseException, limit: int = 300) -> str:
  """An error as one short line (XLA's messages run to pages)."""
  text = " ".join(f"{type(e).__name__}: {e}".split())
  return text if len(text) <= limit else text[: limit - 3] + "..."
