"""bin/benchmark rollout: closed-loop rollout throughput of the jitted engine, after compilation.

  bin/benchmark rollout [--presets nano,tiny] [--agents 32,64,128] [--rollouts 32] [--scenes 1]
      [--map-tokens 2048] [--repeats 2] [--vocab 2048] [--rel-table-points 1024,0] [--threads 1,2] [--flops]
      [--dot-times 8]

For each preset and agent count: S synthetic scenes (`dummy_scene`: all agents real, M map tokens),
a random-init policy and a 2048-token kinematic vocabulary; compiles `make_rollout_fn` once
(compile time reported apart), then times `repeats` calls (the best is reported). Prints
scenes/s, agent-steps/s (simulated agents x rollouts x 16 decisions per second), XLA's memory
estimate of the compiled call (arguments + outputs + temporaries) and the process peak RSS.
--threads T (T > 1): also T calls at once from T threads (as `bin/rollout --threads` runs batches),
reported per scene (wall time / T). --flops: the call's matmul flops (`jaxpr_flops`: every dot,
counted through the 16-decision scan and each decision's scan over the decoder blocks; XLA's cost
analysis counts a loop body once), the rate achieved, and `floor=`: the time those matmuls alone
take at `gemm_peak_gflops`, a lower bound on this program's run time on this machine.
--dot-times N (implies --flops): `isolated=`, the time of those matmuls when each runs as fast as
XLA runs that dot alone (everything else free), and the N costliest matmul shapes.
Peer reference (issue 6): CAT-K's PyTorch SMART-tiny needs ~55 s for 32 rollouts of a 50-agent
scene with 2121 map tokens on the same 2 cores; the last line is `speedup_vs_catk=<float>` for
the tiny preset at the agent count closest to 50 (32 rollouts of one scene vs 55 s).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import itertools
import resource
import time

import jax
import numpy as np

from benchmarks.jaxpr_flops import dot_flops_of, format_rows, isolated_dot_seconds, jaxpr_dots

CATK_TINY_32_ROLLOUTS_S = 55.0  # CAT-K SMART-tiny, 32 sequential rollouts, 50 agents, 2121 map tokens, 2 cores
CATK_AGENTS = 50


def _scenes(num_scenes: int, agents: int, map_tokens: int, seed: int = 0):
  from decompgail_jax.data.loader import stack_scenes
  from decompgail_jax.data.scene import dummy_scene

  rng = np.random.default_rng(seed)
  return stack_scenes([dummy_scene(rng, agents, map_tokens) for _ in range(num_scenes)])


def numpy_policy(mcfg, table, scene, seed: int = 0):
  """(SmartPolicy, params) for one unbatched scene, drawn with numpy (`policy.fast_init`): nothing
  compiles, where `fixtures.init_policy` compiles the init at the scene's sizes."""
  from decompgail_jax.models.policy import SmartPolicy, agent_inputs, fast_init
  from decompgail_jax.tokens import agent as agent_tok
  from decompgail_jax.tokens import map as map_tok

  model = SmartPolicy(mcfg)
  inputs = lambda s: (map_tok.map_tokens(s), agent_inputs(agent_tok.tokenize_scene(s, table), table, s.agent_shape))
  mt, ai = jax.eval_shape(inputs, scene)
  return model, fast_init(model, seed, mt, ai)["params"]


def build(preset: str, agents: int, rollouts: int, num_scenes: int = 1, map_tokens: int = 2048, vocab: int = 2048,
          rel_table_points: int | None = None, *, scenes=None, devices=None, model_overrides=None):
  """The jitted rollout program on dummy scenes, its arguments and (model, mesh): fn(*args) runs it.

  scenes: stacked host scenes to roll out instead (agents, num_scenes and map_tokens then unused;
  params drawn by `numpy_policy`); devices: the mesh's (default all); model_overrides: ModelConfig fields."""
  from decompgail_jax.models import testing as fixtures
  from decompgail_jax.sim.config import RolloutConfig
  from decompgail_jax.sim.rollout import make_rollout_fn, scene_keys
  from decompgail_jax.train.mesh import make_mesh

  table = fixtures.kinematic_table(vocab)
  init = fixtures.init_policy if scenes is None else numpy_policy
  scenes = _scenes(num_scenes, agents, map_tokens) if scenes is None else scenes
  over = dict(model_overrides or {}, **({} if rel_table_points is None else {"rel_table_points": rel_table_points}))
  model, params = init(fixtures.model_cfg(preset, vocab_size=vocab, **over), table, jax.tree.map(lambda a: a[0], scenes))
  devices = jax.devices() if devices is None else list(devices)
  mesh = make_mesh(devices) if scenes.scenario_index.shape[0] % len(devices) == 0 else None
  fn = make_rollout_fn(model, RolloutConfig(num_rollouts=rollouts), mesh)
  keys = scene_keys(jax.random.key(0), scenes.scenario_index)
  args = (params, scenes, keys, table)
  return fn, args, (model, mesh)


def bench_one(preset: str, agents: int, rollouts: int, num_scenes: int, map_tokens: int, vocab: int,
              repeats: int, rel_table_points: int | None = None, threads: tuple = (1,), flops: bool = False,
              dot_times: bool = False) -> dict:
  fn, (params, scenes, keys, table), _ = build(preset, agents, rollouts, num_scenes, map_tokens, vocab,
                                                           rel_table_points)
  t0 = time.perf_counter()
  traced = fn.trace(params, scenes, keys, table)
  compiled = traced.lower().compile()
  compile_s = time.perf_counter() - t0
  mem = compiled.memory_analysis()
  est = None
  if mem is not None:
    est = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes) / 2**20
  def timed(calls: int) -> float:  # best wall time of `calls` concurrent calls, one per thread
    best = float("inf")
    for _ in range(repeats):
      t0 = time.perf_counter()
      if calls == 1:
        jax.block_until_ready(compiled(params, scenes, keys, table))
      else:
        with concurrent.futures.ThreadPoolExecutor(calls) as pool:
          list(pool.map(lambda _: jax.block_until_ready(compiled(params, scenes, keys, table)), range(calls)))
      best = min(best, time.perf_counter() - t0)
    return best

  best = timed(1)
  steps = num_scenes * rollouts * agents * 16
  threaded = {t: timed(t) / t for t in threads if t > 1}  # wall time per call
  gflop, isolated, rows = float("nan"), float("nan"), []
  if flops or dot_times:
    dots = jaxpr_dots(traced.jaxpr)
    gflop = dot_flops_of(dots) / 1e9
    if dot_times:
      isolated, rows = isolated_dot_seconds(dots)
  return dict(preset=preset, agents=agents, rollouts=rollouts, scenes=num_scenes, map_tokens=map_tokens,
              compile_s=compile_s, run_s=best, scenes_per_s=num_scenes / best, agent_steps_per_s=steps / best,
              xla_mem_mib=est, peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
              threaded_run_s=threaded, gflop=gflop, isolated_s=isolated, dot_rows=rows)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark rollout", description=__doc__.splitlines()[0])
  p.add_argument("--presets", default="nano,tiny")
  p.add_argument("--agents", default="32,64,128")
  p.add_argument("--rollouts", type=int, default=32)
  p.add_argument("--scenes", type=int, default=1)
  p.add_argument("--map-tokens", type=int, default=2048)
  p.add_argument("--vocab", type=int, default=2048)
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--rel-table-points", default="",
                 help="comma list of ModelConfig.rel_table_points to compare (0 = exact edge embeddings); "
                      "default: the preset's")
  p.add_argument("--threads", default="1", help="comma list: also time T calls at once from T threads (per scene)")
  p.add_argument("--flops", action="store_true", help="the call's matmul flops, the rate, and their time at gemm peak")
  p.add_argument("--dot-times", type=int, default=0, metavar="N",
                 help="also time each matmul shape alone: their total and the N costliest (implies --flops)")
  a = p.parse_args(argv)
  a.flops = a.flops or a.dot_times > 0
  tables = [int(x) for x in a.rel_table_points.split(",")] if a.rel_table_points else [None]
  try:
    threads = tuple(int(x) for x in a.threads.split(","))
  except ValueError:
    p.error(f"--threads: {a.threads!r} is not a comma list of integers")
  if any(t < 1 for t in threads):
    p.error(f"--threads: counts must be >= 1, got {a.threads!r}")
  from benchmarks.roofline import gemm_peak_gflops
  peak = gemm_peak_gflops()
  print(f"gemm_peak_gflops={peak:.0f} (a jitted 2048x2048 f32 matmul: this machine's scale)", flush=True)
  print(f"devices: {jax.device_count()} x {jax.devices()[0].platform}; rollouts={a.rollouts} scenes={a.scenes} "
        f"map_tokens={a.map_tokens} vocab={a.vocab}", flush=True)
  rows = []
  for preset, agents, tp in itertools.product(a.presets.split(","), (int(x) for x in a.agents.split(",")), tables):
    r = bench_one(preset, agents, a.rollouts, a.scenes, a.map_tokens, a.vocab, a.repeats, tp, threads, a.flops,
                  a.dot_times > 0)
    if tp == tables[0]:  # the first setting is the one compared with CAT-K
      rows.append(r)
    mem = "n/a" if r["xla_mem_mib"] is None else f"{r['xla_mem_mib']:.0f}"
    tag = "" if tp is None else f" rel_table_points={tp}"
    print(f"{preset:5s} agents={agents:4d}{tag} compile={r['compile_s']:7.1f}s run={r['run_s']:8.2f}s "
          f"scenes/s={r['scenes_per_s']:8.3f} agent-steps/s={r['agent_steps_per_s']:10.0f} "
          f"xla_mem={mem}MiB peak_rss={r['peak_rss_mib']:.0f}MiB"
          + (f" matmul_gflop={r['gflop']:.0f} ({r['gflop'] / r['run_s']:.1f} GFLOP/s, floor={r['gflop'] / peak:.2f}s)"
             if a.flops else "")
          + (f" isolated={r['isolated_s']:.2f}s" if a.dot_times else "")
          + "".join(f" threads={t}: {s:.2f}s per call" for t, s in r["threaded_run_s"].items()), flush=True)
    if a.dot_times:
      print(format_rows(r["dot_rows"], a.dot_times), flush=True)
  tiny = [r for r in rows if r["preset"] == "tiny"]
  if tiny and a.rollouts == 32:
    r = min(tiny, key=lambda r: (abs(r["agents"] - CATK_AGENTS), r["agents"]))
    per_scene = r["run_s"] / r["scenes"]
    print(f"tiny at {r['agents']} agents: {per_scene:.2f} s per scene (32 rollouts) vs CAT-K ~{CATK_TINY_32_ROLLOUTS_S:.0f} s "
          f"at {CATK_AGENTS} agents" + (f"; its matmuls alone take {r['gflop'] / r['scenes'] / peak:.2f} s per scene at "
                                        f"gemm peak (20x CAT-K: {CATK_TINY_32_ROLLOUTS_S / 20:.2f} s)" if a.flops else ""))
    for t, s in r["threaded_run_s"].items():  # throughput, T scenes in flight: not the single-scene latency
      print(f"threads={t}: {s / r['scenes']:.2f} s per scene, throughput_vs_catk={CATK_TINY_32_ROLLOUTS_S * r['scenes'] / s:.2f}")
    print(f"speedup_vs_catk={CATK_TINY_32_ROLLOUTS_S / per_scene:.2f}")
  else:
    print("speedup_vs_catk=nan (needs the tiny preset and --rollouts 32)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
