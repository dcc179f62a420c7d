"""`bin/benchmark accelerator`: what one accelerator does at WOMD sizes, in one process, in minutes.

  bin/benchmark accelerator --out DIR [--smoke] [--budget-s S (450; smoke 3600)] [--compile-workers N] [--only a,b]
  (a GPU host's own Python, no .venv: PYTHONPATH=. python3 -m benchmarks.accelerator --out DIR)

Tiny preset, 128 agent slots and configs/data_womd.py's map sizes, on synthetic scenes of that
density made on the fly (`_womd_scenes`). Sections, in the order they run:
  bc                BC train step (forward, backward, AdamW) at 10 scenes per device: scenes/s, peak memory.
  rollout           32 rollouts per scene for a batch of scenes: scenes/s, and (with `metrics`) the
                    projection for the 880-scene 2 % validation split, rollouts plus JAX metrics.
  metrics           the JAX WOSAC metrics of 880 scenes (32 rollouts each) in jitted batches.
  gail              one DecompGAIL iteration (configs/decompgail.py:womd): collect, discriminator, policy.
  bc_per_edge, rollout_per_edge   bc and rollout with model.attention=per_edge (per-edge keys and values,
                    `layers.GraphAttention`) instead of the default associative form: `vs_associative`.
All programs are traced first, then compiled at once on host threads (each one's compile seconds
recorded apart from its run), then run one after another: a warm-up call, then timed calls that
end in `block_until_ready`. A program whose XLA memory estimate exceeds the device's memory, or
that runs out of memory, is rebuilt at half its batch while the budget lasts; every cut and error
is printed and recorded, and the run goes on. DIR/accelerator.json is rewritten after each section;
the last line printed is `summary=<json>`. --smoke: the same code at tiny sizes on CPU (minutes on 2 cores, most of it compiling 8 programs).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPLIT_SCENES = 880  # the 2 % validation split the paper evaluates on
NEEDS = ("jax", "flax", "optax", "orbax.checkpoint", "chex", "ml_collections", "numpy", "grain", "array_record", "tqdm")
SECTIONS = ("bc", "rollout", "metrics", "gail", "bc_per_edge", "rollout_per_edge")


@dataclasses.dataclass(frozen=True)
class Sizes:
  """One run's sizes. model: ModelConfig overrides; the *_batch fields are the first sizes tried."""
  preset: str
  model: tuple
  vocab: int
  fill: dict  # _womd_scenes.Fill fields
  rollouts: int
  rollout_batch: int
  bc_batch: int  # per device
  gail_variant: str  # of configs/decompgail.py
  gail_batch: int
  metrics_scenes: int
  metrics_batch: int
  distinct_scenes: int  # scenes generated; the batches cycle through them
  repeats: int


FULL = Sizes(preset="tiny", model=(), vocab=2048, fill={}, rollouts=32, rollout_batch=8, bc_batch=10,
             gail_variant="womd", gail_batch=10, metrics_scenes=SPLIT_SCENES, metrics_batch=16, distinct_scenes=8,
             repeats=3)
SMOKE = Sizes(preset="nano", model=(("num_map_layers", 1), ("num_agent_layers", 1), ("k_map_map", 8),
                                    ("k_map_agent", 16), ("k_agent_agent", 4), ("rel_table_points", 32)),
              vocab=64, fill=dict(max_agents=8, max_map_tokens=64, max_edge_points=128, max_lane_points=256,
                                  max_signal_lanes=4, agents=8, map_tokens=64, edge_points=100, lane_points=200,
                                  signals=4, eval_agents=3, streets=2, extent=60.0),
              rollouts=2, rollout_batch=2, bc_batch=1, gail_variant="tiny", gail_batch=2, metrics_scenes=8,
              metrics_batch=4, distinct_scenes=2, repeats=1)


class Report:
  """The run's record: printed as it goes, DIR/accelerator.json rewritten after each section."""

  def __init__(self, out_dir: str, head: dict):
    self.path = os.path.join(out_dir, "accelerator.json")
    self.data = dict(head, sections={}, cuts=[], errors={})

  def say(self, line: str) -> None:
    print(line, flush=True)

  def cut(self, section: str, reason: str) -> None:
    self.data["cuts"].append({"section": section, "reason": reason})
    self.say(f"cut {section}: {reason}")

  def error(self, section: str, text: str) -> None:
    self.data["errors"][section] = text
    self.say(f"error {section}: {text}")

  def save(self) -> None:
    tmp = self.path + ".tmp"
    with open(tmp, "w") as f:
      json.dump(self.data, f, indent=1, sort_keys=True, default=str)
    os.replace(tmp, self.path)


class Budget:
  def __init__(self, seconds: float, start: float):
    self.deadline = start + seconds

  def left(self) -> float:
    return self.deadline - time.perf_counter()


class Context:
  """What the sections share: sizes, the one-device mesh, the synthetic scenes."""

  def __init__(self, sizes: Sizes, budget: Budget):
    import jax
    import numpy as np

    from benchmarks._womd_scenes import Fill, womd_scene
    from decompgail_jax.train import mesh as mesh_lib
    self.sizes, self.budget = sizes, budget
    self.later = 0  # sections still to run after the current one
    self.fill = Fill(**sizes.fill)
    self.devices = jax.local_devices()[:1]
    self.mesh = mesh_lib.make_mesh(self.devices)
    rng = np.random.default_rng(0)
    self.distinct = [womd_scene(rng, self.fill, i) for i in range(sizes.distinct_scenes)]
    f = self.fill
    self.data_fields = dict(max_agents=f.max_agents, max_map_tokens=f.max_map_tokens, max_edge_points=f.max_edge_points,
                            max_lane_points=f.max_lane_points, max_signal_lanes=f.max_signal_lanes, num_steps=91)

  def scenes(self, n: int) -> list:
    """n scenes cycling through the distinct ones, each with its own scenario index (its own keys)."""
    import numpy as np
    return [self.distinct[i % len(self.distinct)].replace(scenario_index=np.int32(i)) for i in range(n)]

  def model(self, attention: str) -> dict:
    return dict(self.sizes.model, attention=attention)


# -- sections: build(ctx, size) -> ({program: jax.stages.Lowered}, run(compiled) -> result dict) -----

def _timed(call, repeats: int, budget: Budget) -> dict:
  """A warm-up call, then up to `repeats` timed ones while the budget lasts; call() blocks."""
  t0 = time.perf_counter()
  call()
  warm = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    if times and budget.left() < 2 * warm:
      break
    t0 = time.perf_counter()
    call()
    times.append(time.perf_counter() - t0)
  return {"warmup_s": warm, "run_s": min(times), "mean_s": sum(times) / len(times), "runs": len(times)}


def build_bc(ctx: Context, size: int, attention: str = "associative"):
  import jax

  from benchmarks import _device, train_step
  f, s = ctx.fill, ctx.sizes
  step, state, data = train_step.build(s.preset, f.max_agents, f.max_map_tokens, size, s.vocab, scenes=ctx.scenes(size),
                                       data=ctx.data_fields, devices=ctx.devices, model_overrides=ctx.model(attention))
  box = {"state": state, "loss": None}

  def run(compiled):
    def call():
      box["state"], m = compiled["step"](box["state"], data)
      box["loss"] = float(jax.block_until_ready(m)["loss"])
    r = _timed(call, s.repeats, ctx.budget)
    return dict(r, batch=size, scenes_per_s=size / r["run_s"], loss=box["loss"], memory=_device.memory())
  return {"step": step.trace(state, data).lower()}, run


def build_rollout(ctx: Context, size: int, attention: str = "associative"):
  import jax

  from benchmarks import rollout
  from decompgail_jax.data.loader import stack_scenes
  f, s = ctx.fill, ctx.sizes
  fn, args, _ = rollout.build(s.preset, f.max_agents, s.rollouts, vocab=s.vocab, scenes=stack_scenes(ctx.scenes(size)),
                              devices=ctx.devices, model_overrides=ctx.model(attention))

  def run(compiled):
    r = _timed(lambda: jax.block_until_ready(compiled["rollout"](*args)), s.repeats, ctx.budget)
    return dict(r, scenes=size, rollouts=s.rollouts, agents=f.agents, scenes_per_s=size / r["run_s"],
                agent_steps_per_s=size * s.rollouts * f.agents * 16 / r["run_s"])
  return {"rollout": fn.trace(*args).lower()}, run


def _metric_inputs(ctx: Context):
  """(config, where it came from, scenes, rollouts) of the metrics section: metrics_scenes scenes
  with noisy log futures (a trained policy's, as far as the metrics' cost goes)."""
  import numpy as np

  from benchmarks._metrics_config import metrics_config
  from benchmarks._womd_scenes import noisy_futures
  cfg, source = metrics_config()
  rng = np.random.default_rng(1)
  futures = [noisy_futures(sc, ctx.sizes.rollouts, rng) for sc in ctx.distinct]
  n = ctx.sizes.metrics_scenes
  return cfg, source, ctx.scenes(n), [futures[i % len(futures)] for i in range(n)]


def build_metrics(ctx: Context, size: int):
  import jax
  import numpy as np

  from decompgail_jax.metrics import evaluate as ev
  from decompgail_jax.metrics.map_features import SearchConfig
  cfg, source, scenes, rollouts = _metric_inputs(ctx)
  # The padded sizes and batch function evaluate_rollouts picks for these scenes (its own rule), so
  # that compiling here fills the cache its calls hit; a mismatch would only compile at the warm-up.
  sz = [ev.real_sizes(sc) for sc in ctx.distinct]
  top = lambda k: max(x[k] for x in sz)
  A, E, N, L = ev.bucket(top("agents"), 8), ev.bucket(top("edge"), 16), ev.bucket(top("lane"), 16), ev.bucket(top("signal"), 1)
  K = min(ev.bucket(top("eval"), 4), A)
  fn = ev.make_batch_fn(cfg, K, SearchConfig(prune=True, max_lane_len=ev.bucket(top("lane_len"), 8)))
  stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *xs)
  sb = stack([ev.fit_scene(scenes[0], A, E, N, L)] * size)
  rb = stack([ev.fit_rollouts(rollouts[0], A)] * size)
  budget = ctx.budget

  def run(compiled):
    del compiled  # evaluate_rollouts calls the jitted function, whose cache the compile filled
    t0 = time.perf_counter()
    ev.evaluate_rollouts(scenes[:size], rollouts[:size], cfg, batch_size=size)
    warm = time.perf_counter() - t0
    n = len(scenes)
    # whole batches that fit the budget, leaving the sections after this one theirs
    fit = int(max(budget.left() - 10.0 - 40.0 * ctx.later, 0.0) / max(warm, 1e-6)) * size
    out = {"config_source": source, "batch": size, "warmup_s": warm}
    if fit < n:
      n = max(size, fit)
      out["cut"] = f"{n} of {len(scenes)} scenes (budget)"
    tm = {}
    t0 = time.perf_counter()
    res = ev.evaluate_rollouts(scenes[:n], rollouts[:n], cfg, batch_size=size, timings=tm)
    total = time.perf_counter() - t0
    return dict(out, scenes=n, total_s=total, per_scene_s=total / n, device_s=tm["run_s"] + tm["compile_s"],
                uncertified=tm["uncertified"], padded_sizes=tm["padded_sizes"],
                split_min=SPLIT_SCENES * total / n / 60.0, realism=res["aggregate"].get("realism_meta_metric"))
  return {"metrics": fn.trace(sb, rb).lower()}, run


def build_gail(ctx: Context, size: int):
  from benchmarks import gail_stages
  from decompgail_jax.configlib import load_config
  from decompgail_jax.train import gail
  from decompgail_jax.train.gail_stages import device_limit
  config = load_config(os.path.join(ROOT, "configs", "decompgail.py") + ":" + ctx.sizes.gail_variant)
  config.data.update(ctx.data_fields)
  config.gail.global_batch = size
  spec, table, abstract = gail.abstract_inputs(config, ctx.mesh)
  lowered = gail.lower_stages(spec, ctx.mesh, abstract, gail.abstract_batch(config, ctx.mesh), table,
                              bool(config.gail.fast_compile))
  batch = gail_stages.scene_batch(ctx.scenes(size), ctx.mesh)

  def run(compiled):
    r = gail_stages.time_iteration(compiled, abstract, batch, table, device_limit(spec, ctx.mesh))
    it = r["collect_s"] + r["disc_s"] + r["policy_s"]
    return dict(r, batch=size, iteration_s=it, scenes_per_s=size / it, rollouts=int(config.rollout.num_rollouts))
  return lowered, run


BUILDERS = {
    "bc": (build_bc, "bc_batch"), "rollout": (build_rollout, "rollout_batch"), "metrics": (build_metrics, "metrics_batch"),
    "gail": (build_gail, "gail_batch"),
    "bc_per_edge": (lambda c, n: build_bc(c, n, "per_edge"), "bc_batch"),
    "rollout_per_edge": (lambda c, n: build_rollout(c, n, "per_edge"), "rollout_batch"),
}


# -- driver ---------------------------------------------------------------------------------------

def compile_programs(lowered: dict, workers: int) -> tuple[dict, dict, dict]:
  """({name: compiled}, {name: seconds}, {name: exception}) of Lowered programs, `workers` at once
  (XLA releases the GIL while it compiles); the longest-looking first."""
  def one(name):
    t0 = time.perf_counter()
    c = lowered[name].compile()
    return c, time.perf_counter() - t0

  compiled, seconds, errors = {}, {}, {}
  with concurrent.futures.ThreadPoolExecutor(max(1, workers), thread_name_prefix="compile") as pool:
    futures = {n: pool.submit(one, n) for n in sorted(lowered, key=lambda n: (not n.startswith("gail"), n))}
    for n, fut in futures.items():
      try:
        compiled[n], seconds[n] = fut.result()
      except Exception as e:  # noqa: BLE001 - recorded per program; the others go on
        errors[n] = e
  return compiled, seconds, errors


def _fits(compiled: dict, limit: int | None) -> tuple[dict, str | None]:
  """({program: XLA's memory estimate}, the reason it does not fit the device, or None)."""
  from benchmarks import _device
  est = {k: _device.program_gib(c) for k, c in compiled.items()}
  if limit is None:
    return est, None
  for k, e in est.items():
    if e is not None and e["total_gib"] * _device.GIB > limit:
      return est, f"{k} needs {e['total_gib']:.1f} GiB (XLA's estimate), the device has {limit / _device.GIB:.1f} GiB"
  return est, None


def run_section(name: str, ctx: Context, report: Report, prepared: dict, compiled: dict, seconds: dict) -> None:
  """Runs one section; on a too-large or out-of-memory program rebuilds it at half the batch, while the budget lasts."""
  from benchmarks import _device
  build, field = BUILDERS[name]
  size, run = prepared[name]
  limit = _device.limit_bytes()
  last_compile = max(seconds.values(), default=0.0)
  while True:
    est, why = _fits(compiled, limit)
    if why is None:
      try:
        result = run(compiled)
        report.data["sections"][name] = dict(result, compile_s=seconds, program_gib=est, **{field: size})
        return
      except Exception as e:  # noqa: BLE001 - one section's failure is recorded, the run goes on
        if not _device.is_oom(e):
          report.error(name, _device.one_line(e))
          return
        why = f"out of memory at batch {size}: {_device.one_line(e, 160)}"
    report.cut(name, why)
    if size <= 1:
      return
    if ctx.budget.left() < 1.5 * last_compile + 20.0:
      report.cut(name, f"no budget left to rebuild at batch {size // 2} (compile took {last_compile:.0f} s)")
      return
    size //= 2
    compiled = run = None  # drop the large program's buffers before building the smaller one
    try:
      lowered, run = build(ctx, size)
      compiled, seconds, errors = compile_programs(lowered, 1)
    except Exception as e:  # noqa: BLE001
      report.error(name, _device.one_line(e))
      return
    if errors:
      report.error(name, "; ".join(f"{k}: {_device.one_line(v)}" for k, v in errors.items()))
      return
    last_compile = max(seconds.values(), default=0.0)


def summarize(report: Report, ctx: Context) -> dict:
  """The headline numbers (also the last printed line), with the attention forms compared."""
  sec = report.data["sections"]
  g = lambda s, k: sec.get(s, {}).get(k)
  out = {"device": report.data["device"]["device_kind"], "platform": report.data["device"]["platform"],
         "smoke": report.data["smoke"], "bc_scenes_per_s": g("bc", "scenes_per_s"), "bc_batch": g("bc", "bc_batch"),
         "bc_peak_gib": (g("bc", "memory") or {}).get("peak_gib"),
         "rollout_scenes_per_s": g("rollout", "scenes_per_s"), "rollout_batch": g("rollout", "rollout_batch"),
         "metrics_per_scene_s": g("metrics", "per_scene_s"), "gail_iteration_s": g("gail", "iteration_s"),
         "gail_batch": g("gail", "gail_batch"), "cuts": len(report.data["cuts"]), "errors": sorted(report.data["errors"])}
  if out["rollout_scenes_per_s"] and out["metrics_per_scene_s"]:
    out["split_880_min"] = SPLIT_SCENES * (1.0 / out["rollout_scenes_per_s"] + out["metrics_per_scene_s"]) / 60.0
  for s in ("bc", "rollout"):
    a, b = sec.get(s), sec.get(f"{s}_per_edge")
    if a and b and a.get(f"{s}_batch") == b.get(f"{s}_batch"):  # same sizes: per_edge run time over associative's
      out[f"{s}_per_edge_vs_associative"] = b["run_s"] / a["run_s"]
  out["total_s"] = report.data.get("total_s")
  return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def _print_summary(report: Report, summary: dict) -> None:
  for name, r in report.data["sections"].items():
    comp = sum(r.get("compile_s", {}).values())
    keys = [k for k in ("scenes_per_s", "run_s", "per_scene_s", "iteration_s", "collect_s", "disc_s", "policy_s",
                        "split_min", "loss") if r.get(k) is not None]
    report.say(f"{name:17s} compile={comp:6.1f}s " + " ".join(f"{k}={r[k]:.4g}" for k in keys)
               + (f" peak={r['memory']['peak_gib']}GiB" if (r.get("memory") or {}).get("peak_gib") is not None else ""))
  report.say("summary=" + json.dumps(summary, sort_keys=True))


def missing_packages() -> list[str]:
  import importlib.util
  out = []
  for name in NEEDS:
    try:
      if importlib.util.find_spec(name) is None:
        out.append(name)
    except ModuleNotFoundError:  # a parent package is missing
      out.append(name)
  return out


def main(argv=None) -> int:
  start = time.perf_counter()
  p = argparse.ArgumentParser(prog="benchmark accelerator", description=__doc__.splitlines()[0])
  p.add_argument("--out", required=True, help="folder for accelerator.json (created)")
  p.add_argument("--smoke", action="store_true", help="tiny sizes: the same code on CPU (minutes on 2 cores: it compiles 8 programs)")
  p.add_argument("--budget-s", type=float, default=None,
                 help="seconds for the whole run, set-up included; sections that would not fit are cut (default 450; "
                      "--smoke: 3600, since it checks the code path, not the speed)")
  p.add_argument("--compile-workers", type=int, default=0, help="programs compiled at once (default: min(8, CPUs))")
  p.add_argument("--only", default="", help=f"comma list of sections (default all: {','.join(SECTIONS)})")
  a = p.parse_args(argv)
  if a.budget_s is None:
    a.budget_s = 3600.0 if a.smoke else 450.0
  only = [s for s in a.only.split(",") if s] or list(SECTIONS)
  if bad := [s for s in only if s not in SECTIONS]:
    p.error(f"--only: unknown section(s) {', '.join(bad)} (choose from {', '.join(SECTIONS)})")
  if missing := missing_packages():
    print(f"benchmark accelerator: error: missing Python packages {', '.join(missing)}: install them (offline: "
          "wheels, see docs/performance.md 'Accelerator benchmark')", file=sys.stderr)
    return 2
  # Before JAX starts its backend: the GPU allocator may take most of the memory (JAX's default is 75 %).
  os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.9")
  if a.smoke:  # the smoke run checks the code path: XLA's fast compile settings (xla_options.FAST_COMPILE), as bin/test
    os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")
  os.makedirs(a.out, exist_ok=True)
  import jax

  from benchmarks import _device
  sizes = SMOKE if a.smoke else FULL
  budget = Budget(a.budget_s, start)
  report = Report(a.out, {"benchmark": "accelerator", "smoke": a.smoke, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                          "device": _device.describe(), "sizes": dataclasses.asdict(sizes), "budget_s": a.budget_s,
                          "compilation_cache": getattr(jax.config, "jax_compilation_cache_dir", None) or None})
  dev = report.data["device"]
  report.say(f"# {dev['device_kind']} ({dev['platform']}, {dev['local_devices']} local), jax {dev['jax']}, "
             f"{dev['host_cpus']} host CPUs, memory {dev['memory']}; {'smoke' if a.smoke else 'WOMD'} sizes, "
             f"budget {a.budget_s:.0f} s")
  t0 = time.perf_counter()
  ctx = Context(sizes, budget)
  prepared, lowered = {}, {}
  for name in only:
    build, field = BUILDERS[name]
    try:
      low, run = build(ctx, getattr(sizes, field))
    except Exception as e:  # noqa: BLE001 - a section that cannot even be traced is recorded and skipped
      report.error(name, _device.one_line(e))
      continue
    prepared[name] = (getattr(sizes, field), run)
    lowered.update({f"{name}/{k}": v for k, v in low.items()})
  report.data["setup_s"] = time.perf_counter() - t0
  report.say(f"setup (scenes, inputs, tracing {len(lowered)} programs): {report.data['setup_s']:.1f} s")
  workers = a.compile_workers or min(8, dev["host_cpus"] or 1)
  t0 = time.perf_counter()
  compiled, seconds, errors = compile_programs(lowered, workers)
  report.data["compile"] = {"workers": workers, "wall_s": time.perf_counter() - t0, "seconds": seconds}
  report.say(f"compiled {len(compiled)} programs on {workers} threads in {report.data['compile']['wall_s']:.1f} s: "
             + ", ".join(f"{k}={v:.1f}s" for k, v in seconds.items()))
  for k, e in errors.items():
    report.error(k.split("/")[0], f"compile {k}: {_device.one_line(e)}")
  report.save()
  for i, name in enumerate(prepared):
    ctx.later = len(prepared) - i - 1
    if name in report.data["errors"]:
      continue
    if budget.left() < 15.0:
      report.cut(name, f"budget of {a.budget_s:.0f} s spent")
      continue
    pick = lambda d: {k.split("/", 1)[1]: v for k, v in d.items() if k.split("/")[0] == name}
    t0 = time.perf_counter()
    run_section(name, ctx, report, prepared, pick(compiled), pick(seconds))
    prepared[name] = None  # its inputs and state can go
    r = report.data["sections"].get(name)
    if r is not None:
      report.say(f"{name}: done in {time.perf_counter() - t0:.1f} s: " + json.dumps(
          {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if not isinstance(v, dict)}))
    report.save()
  report.data["total_s"] = time.perf_counter() - start
  report.data["summary"] = summary = summarize(report, ctx)
  report.save()
  _print_summary(report, summary)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
