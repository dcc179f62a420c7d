"""The large-GEMM rate of this machine: the scale against which the model benchmarks' rates read.

  bin/benchmark roofline      # prints gemm_peak_gflops=<float>
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp


def gemm_peak_gflops(n: int = 2048, repeats: int = 10) -> float:
  """Best rate of a jitted n x n float32 matmul on the default device, in GFLOP/s."""
  a = jnp.ones((n, n), jnp.float32)
  f = jax.jit(lambda x: x @ x)
  jax.block_until_ready(f(a))
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(f(a))
    best = min(best, time.perf_counter() - t0)
  return 2.0 * n ** 3 / best / 1e9


if __name__ == "__main__":
  print(f"gemm_peak_gflops={gemm_peak_gflops():.0f}")
