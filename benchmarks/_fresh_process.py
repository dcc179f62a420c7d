"""Run a benchmark's measurement in a fresh Python process (nothing compiled yet, persistent
compilation cache off) and read back the one `RESULT <json>` line it prints."""
from __future__ import annotations

import json
import os
import subprocess
import sys


def run(code: str, args: list, what: str, env: dict | None = None) -> dict:
  """`python -c code *args` from the repository root; `env` (default: this process's) without
  JAX_COMPILATION_CACHE_DIR. Returns the parsed RESULT line; SystemExit naming `what` if the child
  fails or prints none."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root: `benchmarks` imports there
  env = {k: v for k, v in (os.environ if env is None else env).items() if k != "JAX_COMPILATION_CACHE_DIR"}
  out = subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=root, env=env,
                       capture_output=True, text=True, check=False)
  line = next((l for l in out.stdout.splitlines() if l.startswith("RESULT ")), None)
  if out.returncode != 0 or line is None:
    raise SystemExit(f"{what} failed:\n{out.stderr[-3000:]}")
  return json.loads(line[len("RESULT "):])
