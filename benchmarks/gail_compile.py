"""`bin/benchmark gail_compile`: seconds to compile a fine-tune's three jitted stages, one after
another vs several at once (`gail.precompile(config, workers=N)`).

  bin/benchmark gail_compile [--variant quick] [--method configs/decompgail.py] [--workers 1,2]

The config is the demo's fine-tune (`configs/demo.py:VARIANT`, its data sizes and batch); nothing
needs data or a checkpoint (the stages compile from abstract inputs). Each setting runs in a fresh
process with the persistent compilation cache off, so every stage really compiles. Prints one line
per setting and `speedup_vs_sequential=<float>` for the last one against workers=1 (the reference)
measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import time

from benchmarks import _fresh_process as fresh_process

_CHILD = """
import json, sys, time
import jax
jax.config.update("jax_enable_compilation_cache", False)
from decompgail_jax.configlib import load_config
from decompgail_jax.demo import pipeline as pl
from decompgail_jax.train import gail
variant, method, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = load_config("configs/demo.py" + (":" + variant if variant else ""))
config = pl.gail_config(cfg, method, 0)
t0 = time.perf_counter()
secs = gail.precompile(config, workers=workers)
print("RESULT " + json.dumps({"wall": time.perf_counter() - t0, "stages": secs}), flush=True)
"""


def measure(variant: str, method: str, workers: int) -> dict:
  return fresh_process.run(_CHILD, [variant, method, workers], f"benchmark gail_compile: workers={workers}")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark gail_compile", description=__doc__.splitlines()[0])
  p.add_argument("--variant", default="quick", help="configs/demo.py variant ('' = the full study)")
  p.add_argument("--method", default="configs/decompgail.py", help="a fine-tune config spec of configs/demo.py")
  p.add_argument("--workers", default="1,2", help="comma list; the first is the reference")
  a = p.parse_args(argv)
  counts = [int(w) for w in a.workers.split(",")]
  print(f"# {os.cpu_count()} CPUs; configs/demo.py:{a.variant} {a.method}", flush=True)
  rows = []
  for w in counts:
    t0 = time.perf_counter()
    r = measure(a.variant, a.method, w)
    rows.append(r)
    stages = " ".join(f"{k}={v:.1f}s" for k, v in r["stages"].items())
    print(f"workers={w} compile_wall={r['wall']:.1f}s {stages} (process {time.perf_counter() - t0:.0f} s)", flush=True)
  if len(rows) > 1:
    print(f"speedup_vs_sequential={rows[0]['wall'] / rows[-1]['wall']:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
