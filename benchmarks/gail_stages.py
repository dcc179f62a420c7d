"""`bin/benchmark gail_stages`: compile and run seconds of one fine-tuning iteration's three stages
(collect, discriminator update, policy update) at the full demo's sizes, per discriminator
edge-embedding setting (`disc.rel_table_points`: 1024-point tables, or 0 = exact per edge).

  bin/benchmark gail_stages [--methods configs/decompgail.py,configs/ps_gail.py:all] [--points 1024,0]

Each (method, points) pair is a fresh process (persistent compilation cache off): the stages are
lowered from abstract inputs (`gail.lower_stages`, as the loop's first call sees them), compiled,
then run on zero parameters and dummy scenes: a warm-up iteration and a timed one. The last lines
give each setting's discriminator-update time against the first setting's, measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import time

from benchmarks import _fresh_process as fresh_process

_CHILD = """
import json, sys
import jax
jax.config.update("jax_enable_compilation_cache", False)
from benchmarks.gail_stages import bench
print("RESULT " + json.dumps(bench(sys.argv[1], int(sys.argv[2]))), flush=True)
"""


def dummy_batch(config, mesh):
  """`config.gail.global_batch` dummy scenes at `config.data`'s sizes, as the loop's sharded `Batch`."""
  import numpy as np
  from decompgail_jax.data.scene import dummy_scene
  d = config.data
  rng = np.random.default_rng(0)
  return scene_batch([dummy_scene(rng, d.max_agents, d.max_map_tokens, d.max_edge_points, d.max_lane_points,
                                  d.max_signal_lanes) for _ in range(int(config.gail.global_batch))], mesh)


def scene_batch(scenes: list, mesh):
  """Host scenes as the loop's sharded `Batch` (every scene real)."""
  import numpy as np
  from decompgail_jax.data.loader import Batch, stack_scenes
  from decompgail_jax.train import mesh as mesh_lib
  return mesh_lib.shard_batch(Batch(scene=stack_scenes(scenes), mask=np.ones(len(scenes), bool)), mesh)


def time_iteration(compiled: dict, abstract, batch, table, limit) -> dict:
  """{"collect_s", "disc_s", "policy_s"} of one iteration of the compiled stages, after a warm-up one
  (each from a fresh zero state on `abstract`'s shardings: the stages donate theirs). limit: the
  discriminator stage's neighbour limit (`gail_stages.device_limit`)."""
  import jax
  import jax.numpy as jnp
  out = {}
  for _ in range(2):  # warm-up, then the timed iteration
    st = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype, device=s.sharding), abstract)
    t0 = time.perf_counter()
    data, _ = jax.block_until_ready(compiled["collect"](st.policy_params, batch, table, jax.random.key(0), st.step))
    t1 = time.perf_counter()
    _, _, adv, ret, *_ = jax.block_until_ready(
        compiled["disc"](st.disc_params, st.disc_opt_state, data, jax.random.key(0), st.step, limit))
    t2 = time.perf_counter()
    jax.block_until_ready(compiled["policy"](st.policy_params, st.policy_opt_state, data, adv, ret, st.step))
    t3 = time.perf_counter()
    out.update(collect_s=t1 - t0, disc_s=t2 - t1, policy_s=t3 - t2)
  return out


def bench(method: str, points: int) -> dict:
  """{"<stage>_compile_s", "<stage>_s"} of the full demo's fine-tune of `method` (in this process)."""
  from decompgail_jax.configlib import load_config
  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.train import gail, mesh as mesh_lib
  from decompgail_jax.train.gail_stages import device_limit
  config = pl.gail_config(load_config("configs/demo.py"), method, 0)
  config.disc.rel_table_points = points
  mesh = mesh_lib.make_mesh()
  spec, table, abstract = gail.abstract_inputs(config, mesh)
  lowered = gail.lower_stages(spec, mesh, abstract, gail.abstract_batch(config, mesh), table)
  out, compiled = {}, {}
  for name, low in lowered.items():
    t0 = time.perf_counter()
    compiled[name] = low.compile()
    out[f"{name}_compile_s"] = time.perf_counter() - t0
  out.update(time_iteration(compiled, abstract, dummy_batch(config, mesh), table, device_limit(spec, mesh)))
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark gail_stages", description=__doc__.splitlines()[0])
  p.add_argument("--methods", default="configs/decompgail.py,configs/ps_gail.py:all")
  p.add_argument("--points", default="1024,0", help="disc.rel_table_points, comma list; the first is the reference")
  a = p.parse_args(argv)
  methods, points = a.methods.split(","), [int(x) for x in a.points.split(",")]
  print(f"# {os.cpu_count()} CPUs; the full demo's fine-tune sizes (configs/demo.py)", flush=True)
  rows = {}
  for m in methods:
    for n in points:
      r = rows[m, n] = fresh_process.run(_CHILD, [m, n], f"benchmark gail_stages: {m} points={n}", dict(os.environ))
      print(f"{m} points={n}: " + " ".join(f"{k}={v:.2f}" for k, v in r.items()), flush=True)
  for m in methods:
    for n in points[1:]:
      r, b = rows[m, n], rows[m, points[0]]
      print(f"{m} points={n}: disc_vs_points{points[0]}={r['disc_s'] / b['disc_s']:.2f} "
            f"disc_compile_vs_points{points[0]}={r['disc_compile_s'] / b['disc_compile_s']:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
