"""`bin/benchmark rollout_threads`: seconds per scene of an evaluation's rollouts by scenes per call
and calls at once (threads), the evidence for configs/demo.py's rollout_batch and rollout_threads.

  bin/benchmark rollout_threads [--batches 1,2,4] [--threads 1,2,3] [--scenes 8] [--preset nano]
                                [--agents 32] [--map-tokens 512] [--rollouts 32]

For each batch size: one compiled rollout program (`make_rollout_fn`, as `demo.pipeline.policy_rollouts`
builds it) over `--scenes` dummy scenes, run through `sim.driver.rollout_scenes` at each thread count
after a warm-up. The defaults are the demo's sizes (nano, 32 agents, 512 map tokens, 32 rollouts).
The last lines give each setting's time against the first batch size on the first thread count,
measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import time

import jax


def main(argv=None) -> int:
  from benchmarks.rollout import _scenes
  from decompgail_jax.models import testing as fixtures
  from decompgail_jax.sim.config import RolloutConfig
  from decompgail_jax.sim.driver import rollout_scenes
  from decompgail_jax.sim.rollout import make_rollout_fn

  p = argparse.ArgumentParser(prog="benchmark rollout_threads", description=__doc__.splitlines()[0])
  p.add_argument("--batches", default="1,2,4", help="scenes per call, comma list; the first is the reference")
  p.add_argument("--threads", default="1,2,3", help="calls at once, comma list; the first is the reference")
  p.add_argument("--scenes", type=int, default=8)
  p.add_argument("--preset", default="nano")
  p.add_argument("--agents", type=int, default=32)
  p.add_argument("--map-tokens", type=int, default=512)
  p.add_argument("--rollouts", type=int, default=32)
  a = p.parse_args(argv)
  batches = [int(x) for x in a.batches.split(",")]
  threads = [int(x) for x in a.threads.split(",")]
  print(f"# {os.cpu_count()} CPUs; {a.preset}, {a.agents} agents, {a.map_tokens} map tokens, {a.rollouts} rollouts, "
        f"{a.scenes} scenes", flush=True)
  table = fixtures.kinematic_table(2048)
  stacked = _scenes(a.scenes, a.agents, a.map_tokens)
  scenes = [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(a.scenes)]
  model, params = fixtures.init_policy(fixtures.model_cfg(a.preset, vocab_size=2048), table, scenes[0])
  fn = make_rollout_fn(model, RolloutConfig(num_rollouts=a.rollouts))
  key = jax.random.key(0)

  items = [(s, None) for s in scenes]

  def run(n, b, t):
    return list(rollout_scenes(fn, params, table, items[:n], b, key, threads=t))

  per_scene = {}
  for b in batches:
    t0 = time.perf_counter()
    run(b, b, 1)  # compile + warm-up
    print(f"batch={b}: compile + first call {time.perf_counter() - t0:.1f} s", flush=True)
    for t in threads:
      t0 = time.perf_counter()
      run(len(items), b, t)
      per_scene[b, t] = (time.perf_counter() - t0) / a.scenes
      print(f"batch={b} threads={t}: {per_scene[b, t]:.2f} s per scene", flush=True)
  ref = per_scene[batches[0], threads[0]]
  for (b, t), s in per_scene.items():
    print(f"batch={b} threads={t}: time_vs_batch{batches[0]}_threads{threads[0]}={s / ref:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
