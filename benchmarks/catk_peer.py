"""bin/benchmark catk_peer: our rollout and BC step against CAT-K's own, on the same scene, in one run.

  bin/benchmark catk_peer --catk CATK --catk-python /path/to/oracle/bin/python [--preset tiny]
      [--tracks 50] [--tiles 3] [--rollouts 32] [--train-steps 3]

One synthetic scenario of ours (`generate_scenario(0, 0, "val", max_tracks, tiles)`: WOMD's scene shape
at the defaults, 50 agents and ~2100 map pieces). Our side: the scene from our preprocessing, the
preset's policy (numpy-drawn params, CAT-K's 2048-token vocabulary size), R rollouts as one compiled
call and the jitted BC step (compile times apart, then the best / mean of timed calls). CAT-K's side:
`tools/catk_peer.py` under the given interpreter (CAT-K's own environment; nothing of CAT-K is
imported here) on the same scenario: R sequential `inference` calls and its training step. The
machine should be otherwise idle: both sides share its cores. The last lines are
`speedup_vs_catk_rollouts=<float>` and `speedup_vs_catk_train_step=<float>`, each CAT-K's time over ours.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import jax
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def our_scene(tracks: int, tiles: int, seed: int = 0, index: int = 0):
  """(our Scene for generate_scenario(seed, index, "val", tracks, tiles), its data config), the agent
  and map slots cut to the scene's own counts: padding slots cost compute in fixed-shape programs,
  and `bin/rollout`'s agent buckets trim them likewise."""
  from decompgail_jax.data import preprocess as prep, scenario as scn
  from decompgail_jax.data.config import womd_data_config
  from decompgail_jax.data.synthetic.generate import generate_scenario
  cfg = womd_data_config()
  sc = scn.parse_scenario(generate_scenario(seed, index, "val", max_tracks=tracks, tiles=tiles))
  scene, _ = prep.build_scene(sc, cfg, scenario_index=index)
  cfg.max_agents = int(np.asarray(scene.agent_mask).sum())
  cfg.max_map_tokens = int(np.asarray(scene.map_mask).sum())
  scene, _ = prep.build_scene(sc, cfg, scenario_index=index)
  return scene, cfg


def time_ours(preset: str, scene, data_cfg, rollouts: int, train_steps: int) -> dict:
  from benchmarks import rollout as rb, train_step as tb
  from decompgail_jax.data.loader import stack_scenes
  agents = int(np.asarray(scene.agent_mask).sum())
  fn, args, _ = rb.build(preset, 0, rollouts, scenes=stack_scenes([scene]))
  t0 = time.perf_counter()
  compiled = fn.trace(*args).lower().compile()
  roll_compile = time.perf_counter() - t0
  jax.block_until_ready(compiled(*args))  # warm-up
  best = math.inf
  for _ in range(2):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    best = min(best, time.perf_counter() - t0)
  data = {k: data_cfg[k] for k in ("max_agents", "max_map_tokens", "max_edge_points", "max_lane_points",
                                   "max_signal_lanes")}
  step, state, batch = tb.build(preset, data_cfg.max_agents, data_cfg.max_map_tokens, scenes=[scene], data=data,
                                devices=jax.local_devices()[:1])
  t0 = time.perf_counter()
  step = step.trace(state, batch).lower().compile()
  step_compile = time.perf_counter() - t0
  state, m = step(state, batch)
  jax.block_until_ready(m)
  t0 = time.perf_counter()
  for _ in range(train_steps):
    state, m = step(state, batch)
  jax.block_until_ready(m)
  return {"agents": agents, "map_tokens": int(np.asarray(scene.map_mask).sum()), "rollouts_s": best, "rollout_compile_s": roll_compile,
          "train_step_s": (time.perf_counter() - t0) / train_steps, "train_step_compile_s": step_compile}


def time_catk(python: str, catk: str, preset: str, scenario: dict, rollouts: int, train_steps: int) -> dict:
  cmd = [python, os.path.join(REPO, "tools", "catk_peer.py"), "--catk", catk, "--preset", preset,
         "--scenario", json.dumps(scenario), "--rollouts", str(rollouts), "--train-steps", str(train_steps)]
  r = subprocess.run(cmd, capture_output=True, text=True)
  lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
  if r.returncode != 0 or not lines:
    tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
    raise SystemExit(f"benchmark catk_peer: error: the CAT-K side failed (rc {r.returncode}): {tail[0][:300]}")
  return json.loads(lines[-1])


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark catk_peer", description=__doc__.splitlines()[0])
  p.add_argument("--catk", required=True, help="a CAT-K checkout (the folder holding src/)")
  p.add_argument("--catk-python", required=True, help="the interpreter of CAT-K's own environment")
  p.add_argument("--preset", default="tiny", choices=("nano", "mini", "tiny"))
  p.add_argument("--tracks", type=int, default=50)
  p.add_argument("--tiles", type=int, default=3)
  p.add_argument("--rollouts", type=int, default=32)
  p.add_argument("--train-steps", type=int, default=3)
  a = p.parse_args(argv)
  for path, what in ((a.catk_python, "--catk-python"), (os.path.join(a.catk, "src"), "--catk")):
    if not os.path.exists(path):
      p.error(f"{what}: {path} not found")
  scenario = {"seed": 0, "index": 0, "split": "val", "max_tracks": a.tracks, "tiles": a.tiles}
  print(f"scenario {json.dumps(scenario)}; preset {a.preset}; {a.rollouts} rollouts; devices: "
        f"{jax.device_count()} x {jax.devices()[0].platform}", flush=True)
  scene, data_cfg = our_scene(a.tracks, a.tiles)
  ours = time_ours(a.preset, scene, data_cfg, a.rollouts, a.train_steps)
  print(f"ours:  {a.rollouts} rollouts {ours['rollouts_s']:.2f} s (compile {ours['rollout_compile_s']:.0f} s), "
        f"BC step {ours['train_step_s']:.2f} s (compile {ours['train_step_compile_s']:.0f} s) "
        f"({ours['agents']} agents, {ours['map_tokens']} map pieces)", flush=True)
  peer = time_catk(a.catk_python, a.catk, a.preset, scenario, a.rollouts, a.train_steps)
  print(f"CAT-K: {a.rollouts} rollouts {peer['rollouts_s']:.2f} s, training step {peer['train_step_s']:.2f} s "
        f"({peer['agents']} agents, {peer['map_tokens']} map pieces; torch {peer['torch']}, "
        f"{peer['torch_threads']} threads; torch_cluster: {peer['torch_cluster']})", flush=True)
  print(f"speedup_vs_catk_rollouts={peer['rollouts_s'] / ours['rollouts_s']:.2f}")
  print(f"speedup_vs_catk_train_step={peer['train_step_s'] / ours['train_step_s']:.2f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
