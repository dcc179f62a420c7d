"""`bin/benchmark train_step`: BC train-step throughput (forward, backward, AdamW) per model preset.

  bin/benchmark train_step [--presets nano,tiny] [--agents 32,64,128] [--map-tokens 2048]
                           [--batch 1] [--steps 5] [--vocab-size 2048] [--rel-table-points 1024,0]
                           [--dropout-prng rbg,threefry] [--dot-times 8]

Builds dummy scenes (straight-line agents, random map pieces) of the given sizes, compiles the
jitted, donated BC step over all local devices, and times `--steps` steps after one warm-up.
Prints one line per (preset, agents): scenes/s, tokens/s (agent x token-step inputs), compile
seconds, peak memory (device `peak_bytes_in_use` where the backend reports it, else the
process's max RSS) and the step's matmul flops (`jaxpr_flops`: every dot of forward, backward and
update, counted through the scan over the decoder blocks, which XLA's own cost analysis counts once)
with the rate achieved and `floor=`, the time those matmuls alone take at `gemm_peak_gflops`.
--dot-times N: `isolated=`, the time of those matmuls when each runs as fast as XLA runs that dot
alone (everything else free), and the N costliest matmul shapes.
Peer reference (issue 5): CAT-K's PyTorch SMART-tiny needs 6.27 s per training step (forward,
backward, AdamW) on one real 50-agent scene with 2121 map tokens on the same 2 cores; the last line
is `speedup_vs_catk=<float>` for the tiny preset at the agent count closest to 50 (one scene per step).
"""
from __future__ import annotations

import argparse
import itertools
import resource
import time

import jax
import ml_collections
import numpy as np

from benchmarks.jaxpr_flops import dot_flops_of, format_rows, isolated_dot_seconds, jaxpr_dots
from decompgail_jax.data.loader import Batch, stack_scenes
from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import synthetic_tokens_config, tokens_config
from decompgail_jax.train import bc, mesh as mesh_lib, optim, smart_task, state as state_lib
from decompgail_jax.train.task import DataSpec

CATK_TINY_STEP_S = 6.27  # CAT-K SMART-tiny, one 50-agent scene with 2121 map tokens, 2 cores
CATK_AGENTS = 50


def _peak_bytes() -> tuple[int, str]:
  stats = jax.local_devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats:
    return int(stats["peak_bytes_in_use"]), "device"
  return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024, "host-rss"


def build(preset: str, agents: int, map_tokens: int = 2048, batch: int = 1, vocab_size: int = 2048,
          rel_table_points: int | None = None, dropout_prng: str | None = None, *, scenes=None, data=None,
          devices=None, model_overrides=None):
  """The jitted, donated BC step on dummy scenes and its (state, data): step(state, data) -> (state, metrics).

  scenes: `batch` x devices host scenes to train on instead; data: `config.data` fields (the scene
  sizes; default `agents`, `map_tokens` and small metric sizes); devices: the mesh's (default all
  local ones); model_overrides: ModelConfig fields."""
  mesh = mesh_lib.make_mesh(jax.local_devices() if devices is None else devices)
  cfg = ml_collections.ConfigDict()
  # The committed 2048-token vocabulary; other sizes are built from the config's synthetic snippets.
  cfg.tokens = synthetic_tokens_config() if vocab_size == 2048 else tokens_config()
  cfg.tokens.vocab_size = vocab_size
  cfg.model = model_config(preset)
  cfg.model.vocab_size = vocab_size
  if rel_table_points is not None:
    cfg.model.rel_table_points = rel_table_points
  cfg.model.update(dict(model_overrides or {}))
  cfg.train = bc.default_train_config()
  cfg.train.global_batch = batch * mesh.size
  if dropout_prng is not None:
    cfg.train.dropout_prng = dropout_prng
  cfg.data = ml_collections.ConfigDict(dict(max_agents=agents, max_map_tokens=map_tokens, max_edge_points=16,
                                            max_lane_points=16, max_signal_lanes=2, num_steps=91))
  cfg.data.update(dict(data or {}))
  if scenes is None:
    rng = np.random.default_rng(0)
    scenes = [dummy_scene(rng, max_agents=agents, max_map_tokens=map_tokens) for _ in range(cfg.train.global_batch)]
  if len(scenes) != cfg.train.global_batch:
    raise ValueError(f"train_step.build: {len(scenes)} scenes for a batch of {cfg.train.global_batch}")
  host = Batch(scene=stack_scenes(scenes), mask=np.ones(len(scenes), bool))
  task = smart_task.make_task(cfg, DataSpec(host_batch=cfg.train.global_batch))
  task = type(task)(**{**task.__dict__, "train_batches": lambda start: iter(())})
  tx = optim.policy_optimizer(cfg.train)
  key = jax.random.key(0)
  abstract = state_lib.abstract_train_state(task.init_params, tx, key, mesh)
  state = state_lib.create_train_state(task.init_params, tx, key, mesh, host_init=task.host_init)
  step = bc.make_steps(task, tx, cfg.train, mesh, abstract).train
  data = mesh_lib.shard_batch(host, mesh)
  return step, state, data


def bench(preset: str, agents: int, map_tokens: int, batch: int, steps: int, vocab_size: int,
          rel_table_points: int | None = None, dropout_prng: str | None = None, dot_times: bool = False) -> dict:
  step, state, data = build(preset, agents, map_tokens, batch, vocab_size, rel_table_points, dropout_prng)
  t0 = time.perf_counter()
  traced = step.trace(state, data)
  step = traced.lower().compile()
  compile_s = time.perf_counter() - t0
  dots = jaxpr_dots(traced.jaxpr)
  gflop = dot_flops_of(dots) / 1e9
  isolated, rows = isolated_dot_seconds(dots) if dot_times else (float("nan"), [])
  scenes = jax.tree.leaves(data)[0].shape[0]
  state, m = step(state, data)  # warm-up
  jax.block_until_ready(m)
  t0 = time.perf_counter()
  for _ in range(steps):
    state, m = step(state, data)
  jax.block_until_ready(m)
  dt = (time.perf_counter() - t0) / steps
  peak, kind = _peak_bytes()
  n_params = sum(int(np.size(x)) for x in jax.tree.leaves(state.params))
  return dict(preset=preset, params=n_params, agents=agents, map_tokens=map_tokens, scenes=scenes,
              step_s=dt, scenes_per_s=scenes / dt, tokens_per_s=scenes * agents * 18 / dt,
              compile_s=compile_s, gflop=gflop, isolated_s=isolated, dot_rows=rows, peak_gb=peak / 2**30,
              peak_kind=kind, loss=float(m["loss"]))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark train_step", description=__doc__.splitlines()[0])
  p.add_argument("--presets", default="nano,tiny")
  p.add_argument("--agents", default="32,64,128")
  p.add_argument("--map-tokens", type=int, default=2048)
  p.add_argument("--batch", type=int, default=1, help="scenes per device")
  p.add_argument("--steps", type=int, default=5)
  p.add_argument("--vocab-size", type=int, default=2048)
  p.add_argument("--rel-table-points", default="",
                 help="comma list of ModelConfig.rel_table_points to compare (0 = exact edge embeddings); "
                      "default: the preset's")
  p.add_argument("--dropout-prng", default="",
                 help="comma list of train.dropout_prng to compare (rbg, threefry); default: the config's (rbg)")
  p.add_argument("--dot-times", type=int, default=0, metavar="N",
                 help="also time each matmul shape alone: their total and the N costliest")
  args = p.parse_args(argv)
  tables = [int(x) for x in args.rel_table_points.split(",")] if args.rel_table_points else [None]
  prngs = args.dropout_prng.split(",") if args.dropout_prng else [None]
  if bad := [x for x in prngs if x is not None and x not in smart_task.DROPOUT_PRNGS]:
    p.error(f"--dropout-prng: unknown {bad} (choose from {', '.join(smart_task.DROPOUT_PRNGS)})")
  from benchmarks.roofline import gemm_peak_gflops
  peak = gemm_peak_gflops()
  print(f"gemm_peak_gflops={peak:.0f} (a jitted 2048x2048 f32 matmul: this machine's scale)", flush=True)
  print(f"# {mesh_lib.describe()}; map tokens {args.map_tokens}; vocab {args.vocab_size}")
  rows = []
  for preset, a, tp, dp in itertools.product(args.presets.split(","), (int(x) for x in args.agents.split(",")), tables,
                                             prngs):
    r = bench(preset, a, args.map_tokens, args.batch, args.steps, args.vocab_size, tp, dp, args.dot_times > 0)
    if tp == tables[0] and dp == prngs[0]:  # the first setting is the one compared with CAT-K
      rows.append(r)
    tag = ("" if tp is None else f" rel_table_points={tp}") + ("" if dp is None else f" dropout_prng={dp}")
    print(f"{r['preset']:5s} params={r['params']} agents={a:4d}{tag} scenes={r['scenes']} step={r['step_s']:.3f}s "
          f"scenes/s={r['scenes_per_s']:.2f} tokens/s={r['tokens_per_s']:.0f} compile={r['compile_s']:.1f}s "
          f"peak={r['peak_gb']:.2f}GiB({r['peak_kind']}) loss={r['loss']:.3f} matmul_gflop={r['gflop']:.1f} "
          f"({r['gflop'] / r['step_s']:.0f} GFLOP/s, floor={r['gflop'] / peak:.2f}s)"
          + (f" isolated={r['isolated_s']:.2f}s" if args.dot_times else ""), flush=True)
    if args.dot_times:
      print(format_rows(r["dot_rows"], args.dot_times), flush=True)
  tiny = [r for r in rows if r["preset"] == "tiny" and r["scenes"] == 1]
  if tiny:
    r = min(tiny, key=lambda r: (abs(r["agents"] - CATK_AGENTS), r["agents"]))
    print(f"tiny at {r['agents']} agents: {r['step_s']:.2f} s per step vs CAT-K {CATK_TINY_STEP_S} s at {CATK_AGENTS} agents; "
          f"its matmuls alone take {r['gflop'] / peak:.2f} s at gemm peak (5x CAT-K: {CATK_TINY_STEP_S / 5:.2f} s)")
    print(f"speedup_vs_catk={CATK_TINY_STEP_S / r['step_s']:.2f}")
  else:
    print("speedup_vs_catk=nan (needs the tiny preset and one scene per step)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
