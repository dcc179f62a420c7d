"""bin/benchmark synthetic: synthetic-world generation speed, in scenarios per second per core.

  bin/benchmark synthetic [--num 40] [--seed 0]

Generates `--num` training scenarios in this one process (after one warm-up scenario) and divides
by the process CPU time, so the figure is per core and not inflated or deflated by other load on
the machine (wall-clock is printed too). The last line is `scenarios_per_second_per_core=<float>`.
"""
from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark synthetic")
  p.add_argument("--num", type=int, default=40)
  p.add_argument("--seed", type=int, default=0)
  a = p.parse_args(argv)
  from decompgail_jax.data.synthetic import generate

  import numpy as np

  # Calibration: the CPU cost of one small numpy op (the simulator is bound by op overhead), so
  # figures from a loaded or slow machine can be compared (~0.5-1 us on an idle modern core).
  x = np.random.default_rng(0).random(100)
  c0 = time.process_time()
  for _ in range(20000):
    x * 2.0 + 1.0
  op_us = (time.process_time() - c0) / 40000 * 1e6
  generate.generate_scenario(a.seed, 10_000)
  t0, c0 = time.perf_counter(), time.process_time()
  nbytes = 0
  for i in range(a.num):
    nbytes += len(generate.generate_scenario(a.seed, i))
  wall, cpu = time.perf_counter() - t0, time.process_time() - c0
  print(f"scenarios={a.num} cpu_s={cpu:.3f} wall_s={wall:.3f} mean_bytes={nbytes / a.num:.0f} "
        f"numpy_op_us={op_us:.2f}")
  print(f"scenarios_per_second_wall={a.num / wall:.2f}")
  print(f"scenarios_per_second_per_core={a.num / cpu:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
