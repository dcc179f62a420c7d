"""TensorFlow stays out of the main environment: every library module imports without it. Nor does
any module import torch: only `bin/import_catk` reading a Lightning `.ckpt` does, inside that call
(the optional `catk` extra).

The one exception is decompgail_jax/official/worker.py, a script that only the official evaluator's
own interpreter (.venv-wosac/bin/python) runs, by path, in a subprocess.
"""
import pkgutil
import subprocess
import sys

import decompgail_jax


def test_every_module_imports_without_tensorflow():
  names = [m.name for m in pkgutil.walk_packages(decompgail_jax.__path__, "decompgail_jax.")
           if m.name != "decompgail_jax.official.worker"]
  assert len(names) > 50
  code = ("import importlib, sys\n"
          f"for n in {names!r}:\n  importlib.import_module(n)\n"
          "assert 'tensorflow' not in sys.modules, 'tensorflow was imported'\n"
          "assert 'torch' not in sys.modules, 'torch was imported'\n"
          "print(len(sys.modules))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
