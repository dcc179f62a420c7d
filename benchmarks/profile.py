"""`bin/benchmark profile`: where one call of the BC step or the rollout spends its time, by model part.

  bin/benchmark profile [--program rollout|bc_step] [--preset tiny] [--agents 50] [--rollouts 32]
                        [--map-tokens 2048] [--depth 3] [--top 25]

Compiles the program (the same builders as `bin/benchmark rollout` / `train_step`), runs it once to
warm up, then once under `jax.profiler` and once timed with the process CPU clock. Prints the wall
time, the cores kept busy (process CPU seconds / wall seconds: XLA's worker threads spin briefly
before sleeping, so this is an upper bound) and the XLA ops' self time summed over all threads,
grouped by the model module that emitted them (the HLO op's `op_name` metadata cut to --depth
module names, FWD / BWD for the backward pass; `[unnamed] <kind>` for ops XLA created without it).
Shares are of the summed op time, which exceeds the wall time when both cores work at once.
"""
from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile
import time

import jax

_SKIP_EVENTS = ("ThunkExecutor", "ThreadpoolListener", "end:", "SlinkyThreadPool", "while", "call", "conditional")
_SKIP_SCOPES = ("jit(", "jvp(", "transpose(", "vmap(", "while", "body", "closed_call", "checkpoint", "remat")


def op_scopes(hlo_text: str) -> dict[str, str]:
  """HLO instruction name -> its op_name metadata (the JAX scope path), from a compiled module's text;
  a fusion without its own metadata takes its fused computation's root's."""
  out, calls, roots, comp = {}, {}, {}, None
  for line in hlo_text.splitlines():
    if line and not line.startswith(" "):
      m = re.match(r"(?:ENTRY )?%([\w.\-]+) ", line)
      comp = m.group(1) if m else None
      continue
    m = re.match(r"\s*(ROOT )?%([\w.\-]+) = ", line)
    if not m:
      continue
    meta = re.search(r"op_name=\"([^\"]*)\"", line)
    if meta:
      out[m.group(2)] = meta.group(1)
      if m.group(1) and comp:
        roots[comp] = meta.group(1)
    else:
      c = re.search(r"calls=%([\w.\-]+)", line)
      if c:
        calls[m.group(2)] = c.group(1)
  for name, comp in calls.items():
    if comp in roots:
      out[name] = roots[comp]
  return out


def self_times(xspace_path: str) -> collections.Counter:
  """Op name -> summed self time (ns) over the XLA threads of a profile (nested events subtracted)."""
  pd = jax.profiler.ProfileData.from_file(xspace_path)
  total = collections.Counter()
  for plane in pd.planes:
    for line in plane.lines:
      if not line.name.startswith("tf_XLA"):
        continue
      evs = sorted(((e.start_ns, e.duration_ns, e.name) for e in line.events), key=lambda t: (t[0], -t[1]))
      stack = []  # [end, name, time of children, duration]

      def pop(upto):
        while stack and stack[-1][0] <= upto:
          _, name, child, dur = stack.pop()
          total[name] += dur - child
          if stack:
            stack[-1][2] += dur

      for start, dur, name in evs:
        pop(start)
        stack.append([start + dur, name, 0, dur])
      pop(float("inf"))
  return total


def group(times: collections.Counter, scopes: dict[str, str], depth: int) -> collections.Counter:
  """Self times grouped by (FWD|BWD, first `depth` model scopes) of each op's metadata."""
  out = collections.Counter()
  for name, ns in times.items():
    if name.startswith(_SKIP_EVENTS):
      continue
    scope = scopes.get(name)
    if scope is None:
      out["[unnamed] " + re.sub(r"[._]\d+$", "", name)] += ns
      continue
    parts = [p for p in scope.split("/") if p and not p.startswith(_SKIP_SCOPES)]
    out[("BWD " if "transpose(" in scope else "FWD ") + "/".join(parts[:depth])] += ns
  return out


def _program(args):
  """(compiled, run(): one call, blocked) for the chosen program."""
  if args.program == "rollout":
    from benchmarks.rollout import build
    fn, call_args, _ = build(args.preset, args.agents, args.rollouts, 1, args.map_tokens)
    compiled = fn.lower(*call_args).compile()
    return compiled, lambda: jax.block_until_ready(compiled(*call_args))
  from benchmarks.train_step import build
  step, state, data = build(args.preset, args.agents, args.map_tokens)
  compiled = step.lower(state, data).compile()
  box = [state]

  def run():
    box[0], m = compiled(box[0], data)  # the step donates its state
    jax.block_until_ready(m)
  return compiled, run


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark profile", description=__doc__.splitlines()[0])
  p.add_argument("--program", choices=("rollout", "bc_step"), default="rollout")
  p.add_argument("--preset", default="tiny")
  p.add_argument("--agents", type=int, default=50)
  p.add_argument("--rollouts", type=int, default=32, help="rollouts per scene (rollout program)")
  p.add_argument("--map-tokens", type=int, default=2048)
  p.add_argument("--depth", type=int, default=3, help="model scopes kept per group")
  p.add_argument("--top", type=int, default=25, help="groups printed")
  a = p.parse_args(argv)
  compiled, run = _program(a)
  run()  # warm-up
  c0, t0 = os.times(), time.perf_counter()
  run()
  wall, c1 = time.perf_counter() - t0, os.times()
  cpu = (c1.user - c0.user) + (c1.system - c0.system)
  with tempfile.TemporaryDirectory() as d:
    jax.profiler.start_trace(d)
    run()
    jax.profiler.stop_trace()
    files = sorted(glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True))
    if not files:
      raise SystemExit("benchmark profile: the profiler wrote no trace")
    times = self_times(files[-1])
  groups = group(times, op_scopes(compiled.as_text()), a.depth)
  total = sum(groups.values())
  what = f"{a.program} {a.preset} agents={a.agents} map_tokens={a.map_tokens}" + (
      f" rollouts={a.rollouts}" if a.program == "rollout" else "")
  print(f"# {what} on {jax.device_count()} x {jax.devices()[0].platform}")
  print(f"wall={wall:.2f}s cpu={cpu:.2f}s cores_busy={cpu / wall:.2f} of {os.cpu_count()} op_time={total / 1e9:.2f}s "
        f"(summed over threads, profiled call)")
  for k, ns in groups.most_common(a.top):
    print(f"{ns / 1e9:8.3f}s {100 * ns / total:5.1f}%  {k}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
