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
import json
import os
import subprocess
import sys
import time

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
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
  out = subprocess.run([sys.executable, "-c", _CHILD, variant, method, str(workers)], cwd=root, env=env,
                       capture_output=True, text=True, check=False)
  line = next((l for l in out.stdout.splitlines() if l.startswith("RESULT ")), None)
  if out.returncode != 0 or line is None:
    raise SystemExit(f"benchmark gail_compile: workers={workers} failed:\n{out.stderr[-3000:]}")
  return json.loads(line[len("RESULT "):])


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
