"""XLA compiler options for the project's jitted programs: `compiler_options(fast, cpu_level)`.

FAST_COMPILE (`fast=True`): backend optimisation level 0 and no expensive LLVM passes, for smoke
runs and tests; on CPU faster compiles for much slower programs (level 0 alone, for the quick
demo's BC step: 0.68x the compile time, 2.87x the step time).

ROLLOUT_CPU_LEVEL = 2 (LLVM -O2 instead of XLA's default -O3) for the programs that are mostly the
closed-loop rollout (the rollout itself, GAIL's collect stage, the demo's scoring): on CPU they
compiled 12-26% faster at the same run time (0.91-1.04x). Training steps keep XLA's default: the BC
step compiled 25% faster at level 2 but ran 29% slower. All from `bin/benchmark xla_level`.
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
