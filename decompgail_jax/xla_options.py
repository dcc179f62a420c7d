"""XLA compiler options for the project's jitted programs: `compiler_options(fast, cpu_level)`.

FAST_COMPILE (`fast=True`): backend optimisation level 0 and no expensive LLVM passes, for smoke
runs and tests: on CPU faster compiles of much slower programs.

ROLLOUT_CPU_LEVEL = 2 (LLVM -O2 instead of XLA's default -O3) for the programs that are mostly the
closed-loop rollout (the rollout itself, GAIL's collect stage, the demo's scoring): on CPU they
compile faster at the same run time, while training steps run slower at level 2 and keep XLA's
default (`bin/benchmark xla_level`; the figures are in `docs/performance.md`).
Other backends, and a process whose XLA_FLAGS names a level itself (bin/test does), get XLA's defaults.
"""
from __future__ import annotations

import os

import jax

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
ROLLOUT_CPU_LEVEL = 2
_LEVEL_FLAG = "xla_backend_optimization_level"


def compiler_options(fast: bool = False, cpu_level: int | None = None) -> dict | None:
  """`compiler_options` for `jax.jit`: a copy of FAST_COMPILE if fast; else {level: cpu_level} on the
  CPU backend when cpu_level is given and XLA_FLAGS names no level; else None (XLA's defaults)."""
  if fast:
    return dict(FAST_COMPILE)
  if cpu_level is None or _LEVEL_FLAG in os.environ.get("XLA_FLAGS", "") or jax.default_backend() != "cpu":
    return None
  return {_LEVEL_FLAG: int(cpu_level)}


def rollout_compiler_options(fast: bool = False) -> dict | None:
  """`compiler_options(fast, ROLLOUT_CPU_LEVEL)`: for programs that are mostly the rollout."""
  return compiler_options(fast, ROLLOUT_CPU_LEVEL)
