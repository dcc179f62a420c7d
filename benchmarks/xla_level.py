"""`bin/benchmark xla_level`: compile and run seconds of the demo's heaviest programs at each XLA
CPU backend optimisation level (the evidence for `xla_options.ROLLOUT_CPU_LEVEL`).

  bin/benchmark xla_level [--levels 3,2,1,0] [--programs bc_step,rollout,collect] [--preset nano]
                          [--agents 32] [--map-tokens 512] [--batch 4] [--rollouts 32] [--steps 3]

bc_step: the jitted, donated BC step (forward, backward, AdamW) on `--batch` dummy scenes per
device, as `bin/benchmark train_step` builds it; rollout: 32 rollouts of 2 dummy scenes, as
`bin/benchmark rollout`; collect: the quick demo's DecompGAIL collect stage (its config, zero
policy parameters, dummy scenes at its sizes; --preset/--agents/... do not apply). The defaults
are the quick demo's sizes (nano, 32 agents, 512 map tokens). Each (program, level) runs in a
fresh process with XLA_FLAGS naming the level and the persistent compilation cache off, so every
program really compiles; run time is the mean of `--steps` steps (bc_step) or the best of 2
calls (rollout, collect) after a warm-up. The first level is the reference (XLA's default, 3);
the last lines give each other level's compile and run time as ratios to it, measured in the
same run.
"""
from __future__ import annotations

import argparse
import os
import re
import time

from benchmarks import _fresh_process as fresh_process

_CHILD = """
import json, sys
import jax
jax.config.update("jax_enable_compilation_cache", False)
from benchmarks.xla_level import collect_bench
program, preset, agents, map_tokens, batch, rollouts, steps = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:])
if program == "bc_step":
  from benchmarks.train_step import bench
  r = bench(preset, agents, map_tokens, batch, steps, 2048)
  out = {"compile_s": r["compile_s"], "run_s": r["step_s"]}
elif program == "collect":
  out = collect_bench()
else:
  from benchmarks.rollout import bench_one
  r = bench_one(preset, agents, rollouts, 2, map_tokens, 2048, 2)
  out = {"compile_s": r["compile_s"], "run_s": r["run_s"]}
print("RESULT " + json.dumps(out), flush=True)
"""


def collect_bench() -> dict:
  """Compile and best-of-2 run seconds of the quick demo's DecompGAIL collect stage (in this process)."""
  import jax
  import jax.numpy as jnp
  from benchmarks.gail_stages import dummy_batch
  from decompgail_jax.configlib import load_config
  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.train import gail, mesh as mesh_lib
  config = pl.gail_config(load_config("configs/demo.py:quick"), "configs/decompgail.py", 0)
  mesh = mesh_lib.make_mesh()
  spec, table, abstract = gail.abstract_inputs(config, mesh)
  lowered = gail.lower_stages(spec, mesh, abstract, gail.abstract_batch(config, mesh), table)["collect"]
  t0 = time.perf_counter()
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t0
  batch = dummy_batch(config, mesh)
  params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype, device=s.sharding), abstract.policy_params)
  args = (params, batch, table, jax.random.key(0), jnp.zeros(abstract.step.shape, abstract.step.dtype))
  jax.block_until_ready(compiled(*args))  # warm-up
  best = float("inf")
  for _ in range(2):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    best = min(best, time.perf_counter() - t0)
  return {"compile_s": compile_s, "run_s": best}


def measure(program: str, level: int, a: argparse.Namespace) -> dict:
  env = dict(os.environ)
  flags = re.sub(r"--xla_backend_optimization_level=\S+", "", env.get("XLA_FLAGS", "")).split()
  env["XLA_FLAGS"] = " ".join(flags + [f"--xla_backend_optimization_level={level}"])
  args = [program, a.preset, a.agents, a.map_tokens, a.batch, a.rollouts, a.steps]
  return fresh_process.run(_CHILD, args, f"benchmark xla_level: {program} at level {level}", env)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark xla_level", description=__doc__.splitlines()[0])
  p.add_argument("--levels", default="3,2,1,0", help="comma list; the first is the reference")
  p.add_argument("--programs", default="bc_step,rollout,collect")
  p.add_argument("--preset", default="nano")
  p.add_argument("--agents", type=int, default=32)
  p.add_argument("--map-tokens", type=int, default=512)
  p.add_argument("--batch", type=int, default=4, help="bc_step: scenes per device")
  p.add_argument("--rollouts", type=int, default=32)
  p.add_argument("--steps", type=int, default=3, help="bc_step: timed steps")
  a = p.parse_args(argv)
  levels = [int(x) for x in a.levels.split(",")]
  programs = a.programs.split(",")
  if bad := [x for x in programs if x not in ("bc_step", "rollout", "collect")]:
    p.error(f"--programs: unknown {bad} (choose from bc_step, rollout, collect)")
  print(f"# {os.cpu_count()} CPUs; {a.preset}, {a.agents} agents, {a.map_tokens} map tokens", flush=True)
  rows = {}
  for program in programs:
    for level in levels:
      t0 = time.perf_counter()
      r = rows[program, level] = measure(program, level, a)
      print(f"{program} level={level} compile={r['compile_s']:.1f}s run={r['run_s']:.3f}s "
            f"(process {time.perf_counter() - t0:.0f} s)", flush=True)
  ref = levels[0]
  for program in programs:
    for level in levels[1:]:
      r, b = rows[program, level], rows[program, ref]
      print(f"{program} level={level}: compile_vs_level{ref}={r['compile_s'] / b['compile_s']:.2f} "
            f"run_vs_level{ref}={r['run_s'] / b['run_s']:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
