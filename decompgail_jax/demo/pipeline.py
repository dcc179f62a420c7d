"""The demo's stages, each resumable: a stage whose output exists is skipped on the next run.

  data      -> data/synthetic/{train,val,test}.tfrecord-*        (bin/make_synthetic)
  caches    -> data/cache/{training,validation,testing}/          (bin/preprocess)
  baselines -> runs/demo/eval/{log_replay,tokenized_log,stand_still,constant_velocity}.json  (JAX WOSAC metrics)
  bc        -> runs/demo/bc/                                       (bin/train_bc, nano preset)
  fine-tune -> runs/demo/<method>/seed<k>/                         (bin/train_gail)
  eval      -> runs/demo/eval/<run>.json                           (32 rollouts per validation scene)
"""
from __future__ import annotations

import functools
import importlib.resources
import json
import os
import sys
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from decompgail_jax.compile_ahead import Background
from decompgail_jax.configlib import load_config
from decompgail_jax.data import preprocess as prep, scenario as scn
from decompgail_jax.data.cache import SceneDataSource
from decompgail_jax.data.loader import Batch, empty_scene_like, stack_scenes
from decompgail_jax.data.scene import abstract_scene, CURRENT_INDEX, NUM_FUTURE
from decompgail_jax.data.synthetic import generate
from decompgail_jax.errors import UserError
from decompgail_jax.metrics.evaluate import evaluate_rollouts
from decompgail_jax.metrics.wosac import Rollouts
from decompgail_jax.models.policy import param_shapes, SmartPolicy
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.sim import output as sim_out, rollout as sim
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.sim.driver import rollout_scenes
from decompgail_jax.sim.output import wosac_rollouts
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import bc, checkpointing, gail, mesh as mesh_lib
from decompgail_jax.train.smart_task import load_vocabulary
from decompgail_jax.viz import render, trajectories as tj
from decompgail_jax.xla_options import rollout_compiler_options

SPLIT_CACHE = {"train": "training", "val": "validation", "test": "testing"}


def log(msg: str) -> None:
  print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _write_json(path: str, obj) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def stage_times(path: str, sitting: dict[str, float]) -> dict[str, tuple[float, float]]:
  """{stage: (seconds over every sitting of this workdir, seconds in this one)}: a resumed demo
  adds the rest of an interrupted stage's work, a rerun of a finished one its few seconds of reuse,
  so the report keeps the time the work took. The running totals live in `path` (JSON, atomic)."""
  past = {}
  if os.path.exists(path):
    try:
      with open(path) as f:
        past = {str(k): float(v) for k, v in json.load(f).items()}
    except (OSError, ValueError, TypeError, AttributeError):
      log(f"{path}: unreadable stage times; starting them again")
  total = {k: past.get(k, 0.0) + float(sitting.get(k, 0.0)) for k in {**past, **sitting}}
  _write_json(path, total)
  order = list(sitting) + [k for k in past if k not in sitting]
  return {k: (total[k], float(sitting.get(k, 0.0))) for k in order}


def default_vocab_path() -> str:
  """The committed default vocabulary, built from the synthetic training split (bin/build_vocab)."""
  return str(importlib.resources.files("decompgail_jax") / "assets" / "vocab_synthetic.npz")


# -- data ---------------------------------------------------------------------------------------------
def ensure_data(cfg: ml_collections.ConfigDict) -> dict[str, list[str]]:
  syn = ml_collections.ConfigDict({"output": cfg.data_root, "seed": cfg.seed, "workers": cfg.workers,
                                   "max_tracks": cfg.max_tracks, "splits": cfg.splits.to_dict()})
  t0 = time.time()
  out = generate.ensure_datasets(syn)
  log(f"synthetic splits ready in {cfg.data_root}/ ({time.time() - t0:.0f} s): "
      + ", ".join(f"{k} {len(v)} shards" for k, v in out.items()))
  return out


def ensure_caches(cfg: ml_collections.ConfigDict, data_cfg: ml_collections.ConfigDict) -> dict[str, str]:
  out = {}
  for split, name in SPLIT_CACHE.items():
    d = os.path.join(cfg.cache_root, name)
    m = prep.preprocess(os.path.join(cfg.data_root, f"{split}.tfrecord*"), d, data_cfg, workers=int(cfg.workers),
                        split=name, progress=True)
    log(f"cache {d}: {m['scenarios']} scenes, {m['skipped']} skipped")
    out[split] = d
  return out


def load_eval_scenes(cache_dir: str, n: int):
  """The first n scenes of a cache (numpy Scenes) and their scenario ids."""
  src = SceneDataSource(cache_dir)
  ids_table = prep.load_manifest(cache_dir)["scenario_ids"]
  scenes = [src[i] for i in range(min(n, len(src)))]
  ids = [ids_table[int(s.scenario_index)] for s in scenes]
  return scenes, ids


# -- evaluation ---------------------------------------------------------------------------------------
# The baseline kinds of `baseline_rollouts` and their report labels, in the report's row order.
BASELINES = (("log_replay", "Log replay"), ("tokenized_log", "Tokenized log"), ("stand_still", "Stand-still"),
             ("constant_velocity", "Constant velocity"))


@functools.lru_cache(maxsize=2)
def _tokenized_log_fn(heading_threshold: float):
  """`sim.rollout.tokenized_log` of one scene, jitted (every cached scene has the same shapes: one compile)."""
  def tokenized_log_program(scene, table):
    return sim.tokenized_log(scene, table, heading_threshold)
  return jax.jit(tokenized_log_program)


def baseline_futures(scene, kind: str, table=None, heading_threshold: float = 1.5) -> np.ndarray:
  """f32 [A, 80, 4]: (x, y, z, heading) of one baseline at steps 11..90 of a numpy scene.

  log_replay: the logged future, invalid steps as stored (the metrics mask them).
  tokenized_log: the log replayed through the vocabulary `table`, the tokens' ceiling: the log-replay
    policy's poses, `RolloutConfig(teacher_forced=True)`, from the engine's own code
    (`sim.rollout.tokenized_log`). Those poses depend on no params (the model only scores the log
    tokens), so no model runs and the rollout program is not compiled again.
  stand_still: every agent holds its current (step-10) pose.
  constant_velocity: the current velocity and heading, continued.
  """
  xyz, head = np.asarray(scene.agent_xyz, np.float32), np.asarray(scene.agent_heading, np.float32)
  cur = CURRENT_INDEX
  now = np.concatenate([xyz[:, cur], head[:, cur, None]], -1)  # [A, 4]
  if kind == "log_replay":
    return np.concatenate([xyz[:, cur + 1:cur + 1 + NUM_FUTURE], head[:, cur + 1:cur + 1 + NUM_FUTURE, None]], -1)
  if kind == "tokenized_log":
    if table is None:
      raise ValueError("baseline tokenized_log needs the vocabulary table")
    x, y, z, h = jax.device_get(_tokenized_log_fn(float(heading_threshold))(scene, table))
    return np.stack([x, y, z, h], -1).astype(np.float32)
  if kind == "stand_still":
    return np.repeat(now[:, None], NUM_FUTURE, 1)
  if kind == "constant_velocity":
    t = np.arange(1, NUM_FUTURE + 1, dtype=np.float32) * 0.1
    v = np.asarray(scene.agent_vel, np.float32)[:, cur]
    fut = np.repeat(now[:, None], NUM_FUTURE, 1)
    fut[..., :2] += v[:, None, :2] * t[None, :, None]
    return fut
  raise ValueError(f"unknown baseline {kind!r} (choose from {[k for k, _ in BASELINES]})")


def baseline_rollouts(scenes, kind: str, num_rollouts: int, table=None, heading_threshold: float = 1.5) -> list:
  """A baseline's futures (`baseline_futures`; all deterministic, so `num_rollouts` identical copies) as
  metrics `Rollouts` [R, A, 80] per scene, in the scenes' agent order."""
  out = []
  for s in scenes:
    fut = np.repeat(baseline_futures(s, kind, table, heading_threshold)[None].astype(np.float32), num_rollouts, 0)
    out.append(Rollouts(x=fut[..., 0], y=fut[..., 1], z=fut[..., 2], heading=fut[..., 3]))
  return out


def evaluate(scenes, ids, rollouts, path: str, batch_size: int = 4, key=None) -> dict:
  """WOSAC 2025 metrics of the rollouts, written to `path` (with `key` under "demo": what was scored)."""
  t0 = time.time()
  res = evaluate_rollouts(scenes, rollouts, "2025", scenario_ids=ids, batch_size=batch_size)
  if key is not None:
    res = {**res, "demo": key}
  _write_json(path, res)
  b = res["buckets"]
  log(f"{os.path.basename(path)}: metametric {b['realism_meta_metric']:.4f}, minADE {b['min_ade']:.3f} "
      f"({len(ids)} scenes, {time.time() - t0:.0f} s)")
  return res


def cached_evaluate(scenes, ids, make_rollouts, path: str, key) -> dict:
  """The evaluation at `path` when it scored exactly `key` (its "demo" entry), else `evaluate` of
  `make_rollouts()` (called only then)."""
  if os.path.isfile(path):
    with open(path) as f:
      res = json.load(f)
    if res.get("demo") == key:
      log(f"{path}: reused")
      return res
  return evaluate(scenes, ids, make_rollouts(), path, key=key)


# XLA optimisation level 0 (the demo's fast_compile): on CPU about half the compile time.


@functools.lru_cache(maxsize=4)
def _rollout_fn(model, rcfg, fast_compile: bool):
  """One jitted rollout per (model, settings): BC and every fine-tune share a single compile."""
  return sim.make_rollout_fn(model, rcfg, compiler_options=rollout_compiler_options(fast_compile))


def _on_device(tree):
  """ShapeDtypeStructs of a tree of shapes, placed as `jax.device_put(x, jax.local_devices()[0])` places."""
  dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=dev), tree)


def precompile_policy_rollouts(config, num_rollouts: int, batch: int, fast_compile: bool = False,
                               top_k: int = 48) -> float:
  """Compiles `policy_rollouts`' program for a policy of `config` (a BC config: model, tokens,
  data) before any params exist; returns the seconds it took."""
  t0 = time.perf_counter()
  model = SmartPolicy(ModelConfig.from_config(config.model))
  table = agent_tok.vocab_table(load_vocabulary(config.tokens))
  mt, _, inp = gail.template_inputs(config, table, model.cfg.hidden_dim)
  params = _on_device(param_shapes(model, mt, inp))
  sb = abstract_scene(config.data, batch)  # stack_scenes of `batch` cached scenes, as shapes
  keys = jax.eval_shape(lambda s: sim.scene_keys(jax.random.key(0), s), sb.scenario_index)
  fn = _rollout_fn(model, RolloutConfig(num_rollouts=num_rollouts, top_k=int(top_k)), bool(fast_compile))
  fn.trace(params, sb, keys, table).lower().compile()
  return time.perf_counter() - t0


def policy_rollouts(model, params, table, scenes, num_rollouts: int, seed: int, batch: int, rollout_cfg=None,
                    fast_compile: bool = False, threads: int = 1):
  """`num_rollouts` closed-loop rollouts per scene of a policy, as metrics `Rollouts` per scene.

  threads: scene batches run this many at a time (`sim.driver.rollout_scenes`; one compiled program,
  and the same rollouts, since a scene's key is its own)."""
  rcfg = rollout_cfg or RolloutConfig(num_rollouts=num_rollouts)
  fn = _rollout_fn(model, rcfg, bool(fast_compile))
  # One placement for every policy: a fine-tune's params live on its 1-device mesh (NamedSharding), a
  # restored checkpoint's on the device (SingleDeviceSharding), and jit compiles once per input sharding.
  params = jax.device_put(params, jax.local_devices()[0])
  return list(rollout_scenes(fn, params, table, [(s, None) for s in scenes], batch, jax.random.key(seed),
                             threads=threads, convert=wosac_rollouts))


# -- compiling ahead ----------------------------------------------------------------------------------
def compile_ahead(cfg: ml_collections.ConfigDict, bc_cfg: ml_collections.ConfigDict, seed: int, workers: int = 1):
  """A `compile_ahead.Background` of `workers` threads compiling, in the order the study
  needs them, the programs that do not need BC first: the policy rollouts of the evaluations, each
  fine-tune's three stages (shared stages compile once; the figures reuse DecompGAIL's). It pays where
  cores would idle while the study runs one program at a time, not on 2 cores (configs/demo.py)."""
  bg = Background(workers=workers)
  # A rerun of a finished demo needs none of them: skip what is done (an unsubmitted job's wait is free).
  methods = {n: s for n, s in cfg.methods.items() if not is_clsft(cfg, n)}  # CLSFT: no GAIL stages
  todo = {n: s for n, s in methods.items() if not _finished(run_workdir(cfg, n, seed), int(cfg.gail_iterations))}
  evals = ["bc"] + [f"{run_slug(n)}_seed{seed}" for n in methods]
  if todo or not all(os.path.isfile(os.path.join(cfg.workdir, "eval", f"{e}.json")) for e in evals):
    bg.submit("policy rollouts", lambda: precompile_policy_rollouts(bc_cfg, int(cfg.num_rollouts), int(cfg.rollout_batch),
                                                                    bool(cfg.fast_compile), int(cfg.top_k)))
  for name, spec in todo.items():
    bg.submit(f"fine-tune {name}", lambda spec=spec: gail.precompile(gail_config(cfg, spec, seed), workers=1))
  return bg


def _finished(workdir: str, iterations: int) -> bool:
  """Whether a fine-tune's workdir holds its final checkpoint (a rerun trains nothing)."""
  if not os.path.isdir(os.path.join(workdir, "checkpoints")):
    return False
  ck = checkpointing.Checkpointer(workdir, read_only=True)
  try:
    return (ck.latest_step() or 0) >= iterations
  finally:
    ck.close()


# -- training -----------------------------------------------------------------------------------------
def bc_config(cfg: ml_collections.ConfigDict):
  return load_config(f"configs/bc_nano.py:{cfg.cache_root}", list(cfg.data_overrides) + list(cfg.model_overrides) + [
      f"train.num_steps={int(cfg.bc_steps)}", f"train.global_batch={int(cfg.bc_batch)}",
      f"train.log_every={max(1, int(cfg.bc_steps) // 20)}",
      f"train.eval_every={int(cfg.bc_steps) if cfg.bc_eval else 0}",
      f"train.checkpoint_every={max(1, int(cfg.bc_steps) // 4)}", "train.eval_max_batches=2",
      f"train.seed={int(cfg.seed)}"] + list(cfg.bc_overrides))


def shipped_bc(name: str, bc_cfg: ml_collections.ConfigDict) -> str:
  """The checkpoint folder of a shipped BC policy, after checking that the demo's model, tokens and
  data sizes are the ones it was trained with (the fine-tunes restore it into them)."""
  try:
    path = checkpointing.resolve_checkpoint(name)
    shipped = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(path))
  except (ValueError, FileNotFoundError) as e:
    raise UserError(f"bc_init={name!r}: {e}") from None
  if ModelConfig.from_config(shipped.model) != ModelConfig.from_config(bc_cfg.model):
    raise UserError(f"bc_init={name!r}: its model config differs from the demo's (model_overrides); "
                    "use bin/demo --retrain-bc")
  for field in ("max_agents", "max_map_tokens"):
    if int(shipped.data[field]) != int(bc_cfg.data[field]):
      raise UserError(f"bc_init={name!r}: trained with data.{field}={shipped.data[field]}, the demo uses "
                      f"{bc_cfg.data[field]}; use bin/demo --retrain-bc")
  log(f"BC: the shipped policy {name} ({path})")
  return path


def train_bc(cfg: ml_collections.ConfigDict) -> str:
  workdir = os.path.join(cfg.workdir, "bc")
  t0 = time.time()
  res = bc.train_and_evaluate(bc_config(cfg), workdir)
  if res.stopped_by is not None:
    raise UserError(f"{workdir}: BC was stopped by signal {res.stopped_by}; rerun bin/demo to resume")
  loss = res.last_metrics.get("loss")
  log(f"BC nano: {res.update} updates, " + (f"last loss {loss:.3f}" if loss is not None else "already done")
      + f" ({time.time() - t0:.0f} s) -> {workdir}")
  return workdir


def gail_config(cfg: ml_collections.ConfigDict, spec: str, seed: int, extra: Sequence[str] = ()):
  path, _, variant = spec.partition(":")
  return load_config(f"{path}:{cfg.cache_root}{',' + variant if variant else ''}",
                     list(cfg.data_overrides) + list(cfg.model_overrides) + [
      f"gail.num_iterations={int(cfg.gail_iterations)}", f"gail.eval_every={int(cfg.gail_eval_every)}",
      f"gail.global_batch={int(cfg.gail_batch)}",
      f"gail.eval_batch={min(int(cfg.rollout_batch), int(cfg.gail_eval_scenes))}",
      f"gail.eval_threads={int(cfg.rollout_threads)}",
      f"gail.eval_num_scenes={int(cfg.gail_eval_scenes)}", f"gail.seed={int(seed)}",
      f"disc.runtime_k={bool(cfg.disc_runtime_k)}"] + list(cfg.gail_overrides) + list(extra))


def train_gail(cfg: ml_collections.ConfigDict, name: str, spec: str, seed: int, bc_workdir: str,
               extra: Sequence[str] = ()):
  """Fine-tunes (or resumes) one method and seed from `bc_workdir`'s policy; `extra`: overrides after
  the config's. Returns (workdir, the final policy params)."""
  workdir = run_workdir(cfg, name, seed)
  t0 = time.time()
  res = gail.train_and_evaluate(gail_config(cfg, spec, seed, extra), workdir, init=bc_workdir,
                                desc=f"{name} seed {seed}")
  if res.stopped_by is not None:
    raise UserError(f"{workdir}: fine-tuning was stopped by signal {res.stopped_by} (checkpoint saved); rerun the same command to resume")
  log(f"{name} seed {seed}: {res.iteration} iterations ({time.time() - t0:.0f} s) -> {workdir}")
  return workdir, res.state.policy_params


def clsft_config(cfg: ml_collections.ConfigDict, spec: str, seed: int, init: str):
  """CAT-K's closed-loop SFT (configs/clsft.py on the study's caches) of the policy in `init`."""
  steps = int(cfg.clsft_steps)
  return load_config(f"{spec.partition(':')[0]}:{cfg.cache_root}", list(cfg.data_overrides) + list(cfg.model_overrides) + [
      f"train.num_steps={steps}", f"train.eval_every={int(cfg.clsft_eval_every)}",
      f"train.checkpoint_every={max(1, min(int(cfg.clsft_eval_every), steps))}", f"train.seed={int(seed)}",
      f"train.init_checkpoint={init}"] + list(cfg.clsft_overrides))


def train_clsft(cfg: ml_collections.ConfigDict, name: str, spec: str, seed: int, bc_workdir: str):
  """Closed-loop SFT (or its resume) of one seed from `bc_workdir`'s policy (a BC-trainer run, as
  bin/train_clsft); returns (workdir, the final params)."""
  workdir = run_workdir(cfg, name, seed)
  t0 = time.time()
  res = bc.train_and_evaluate(clsft_config(cfg, spec, seed, bc_workdir), workdir)
  if res.stopped_by is not None:
    raise UserError(f"{workdir}: closed-loop SFT was stopped by signal {res.stopped_by} (checkpoint saved); rerun the same command to resume")
  log(f"{name} seed {seed}: {res.update} updates ({time.time() - t0:.0f} s) -> {workdir}")
  return workdir, res.state.params


def is_clsft(cfg: ml_collections.ConfigDict, name: str) -> bool:
  """Whether method `name` is CAT-K's closed-loop SFT (`clsft_methods`: a BC-trainer run), not a GAIL fine-tune."""
  return name in cfg.get("clsft_methods", ())


def run_workdir(cfg: ml_collections.ConfigDict, name: str, seed: int) -> str:
  """Where one method's seed trains (checkpoints, full logs): WORKDIR/<slug>/seed<k>."""
  return os.path.join(cfg.workdir, run_slug(name), f"seed{seed}")


def run_slug(name: str) -> str:
  return "".join(ch if ch.isalnum() else "_" for ch in name.lower()).strip("_").replace("__", "_")


# -- figures ------------------------------------------------------------------------------------------
def score_rollouts(gail_workdir: str, scenes, ids, seed: int, path: str) -> str:
  """One DecompGAIL rollout per scene with the decomposed discriminator's scores, as a rollout .npz.

  Extra per-agent arrays [S, 1, A, 16]: reward (r_t^i), scene_realism (S_t^i) and inter_with_sdc
  (I_t^{sdc,i}: the SDC's interaction realism with agent i; NaN where i is not its neighbour).
  Computed by the fine-tune's own compiled stages (`gail.score_batch`): no program of its own.
  """

  run = gail.load_run(gail_workdir, mesh=mesh_lib.make_mesh())  # the mesh it trained on (train_gail)
  S, k = int(run.config.gail.global_batch), len(scenes)
  if not 0 < k <= S:
    raise UserError(f"figure_scenes={k}: must be between 1 and the fine-tune's gail.global_batch={S}")
  scenes = list(scenes)
  batch = Batch(scene=stack_scenes(scenes + [empty_scene_like(scenes[0])] * (S - k)), mask=np.arange(S) < k)
  ro, scored = jax.device_get(gail.score_batch(run, batch, jax.random.key(seed)))
  first = lambda a: np.asarray(a)[:k, :1]  # the real scenes, their first rollout
  ro = jax.tree.map(lambda a: np.asarray(a)[:k], ro)
  ro = ro.replace(x=ro.x[:, :1], y=ro.y[:, :1], z=ro.z[:, :1], heading_10hz=ro.heading_10hz[:, :1])
  pol = jax.tree.map(first, scored["policy"])
  sb = stack_scenes(scenes)
  d = sim_out.rollout_arrays(ro, sb, ids)
  d["reward"] = first(scored["reward"]).astype(np.float32)
  d["scene_realism"] = np.asarray(jax.nn.sigmoid(pol.scene_logit), np.float32)
  S, R, A, D = d["reward"].shape
  inter = np.full((S, R, A, D), np.nan, np.float32)
  if pol.inter_logit is not None:
    I = np.asarray(jax.nn.sigmoid(jnp.asarray(pol.inter_logit)))  # [S, R, A, D, K]
    idx, mask = np.asarray(pol.pair_idx), np.asarray(pol.pair_mask)
    for s in range(S):
      sdc = int(np.argmax(np.asarray(sb.agent_role)[s, :, 0]))
      for t in range(D):
        for j in np.flatnonzero(mask[s, 0, sdc, t]):
          inter[s, 0, idx[s, 0, sdc, t, j], t] = I[s, 0, sdc, t, j]
  d["inter_with_sdc"] = inter
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "wb") as f:
    np.savez(f, **d)
  os.replace(tmp, path)
  return path


def ensure_score_rollouts(gail_workdir: str, scenes, ids, seed: int, path: str, source) -> str:
  """`score_rollouts`, reused when `path` exists and its sidecar `path`.json names the same scenes and run."""
  key = {"scenario_ids": list(ids), "seed": int(seed), "workdir": os.path.abspath(gail_workdir), "source": source}
  side = path + ".json"
  if os.path.isfile(path) and os.path.isfile(side):
    with open(side) as f:
      if json.load(f) == key:
        log(f"{os.path.basename(path)}: reused")
        return path
  t0 = time.time()
  score_rollouts(gail_workdir, scenes, ids, seed, path)
  _write_json(side, key)
  log(f"{os.path.basename(path)}: discriminator scores of {len(ids)} DecompGAIL rollouts ({time.time() - t0:.0f} s)")
  return path


def render_score_figures(npz: str, scenario_paths: Sequence[str], out_dir: str) -> dict[str, str]:
  """Figures 5 and 6-7 layouts for the scenes of a `score_rollouts` file."""
  ro = tj.load_rollouts(npz)
  wanted = {str(s): i for i, s in enumerate(ro.scenario_id)}
  found = {}
  for p in scenario_paths:
    for _, sc in scn.read_scenarios(p):
      if sc.scenario_id in wanted:
        found[sc.scenario_id] = sc
  steps = [15, 40, 70]
  strips_r, strips_e = [], []
  for sid, s in wanted.items():
    sc = found[sid]
    sim = tj.simulated_trajectories(sc, ro, s, 0)
    rew = tj.scalar_per_step(sc, ro, s, 0, "reward")
    strips_r.append(render.render_strip(sc, steps, sim, render.scalar_coloring(rew, "viridis", "agent reward r_t^i"),
                                        radius=50.0, panel_px=360))
    sdc_row = int(np.argmax(sc.tracks.is_sdc))
    scene_r = tj.scalar_per_step(sc, ro, s, 0, "scene_realism")[sdc_row]
    inter = tj.scalar_per_step(sc, ro, s, 0, "inter_with_sdc")
    strips_e.append(render.render_strip(sc, steps, sim, render.ego_coloring(sdc_row, scene_r, inter),
                                        radius=50.0, panel_px=360))
  out = {}
  for key, strips in (("reward", strips_r), ("realism", strips_e)):
    w = max(im.shape[1] for im in strips)
    img = np.concatenate([np.pad(im, ((0, 0), (0, w - im.shape[1]), (0, 0)), constant_values=255) for im in strips], 0)
    out[key] = render.save_png(os.path.join(out_dir, f"{key}.png"), img)
  return out
