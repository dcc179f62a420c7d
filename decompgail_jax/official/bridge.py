"""Main-venv side of the official WOSAC evaluator: runs `worker.py` in .venv-wosac subprocesses.

The main environment never imports TensorFlow. `run_official` reads the scenarios here (protobuf only),
validates the rollouts, splits the scenarios across worker processes (each gets its own TFRecord and
rollouts `.npz` in a temporary directory), runs `.venv-wosac/bin/python worker.py` in parallel and
merges their JSON. `time_official` returns the per-scenario time of the official metric call.
"""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from decompgail_jax.data import tfrecord
from decompgail_jax.errors import UserError
from decompgail_jax.submission import ROLLOUT_KEYS, load_rollouts_npz, save_rollouts_npz, validate_rollouts

REPO_ROOT = Path(__file__).resolve().parents[2]
VENV = REPO_ROOT / ".venv-wosac"
WORKER = Path(__file__).resolve().with_name("worker.py")
SETUP = REPO_ROOT / "bin" / "setup_official"
CONFIGS = ("2025", "2024")
_ERROR_PREFIX = "official worker: error: "


def official_python() -> Path:
  return VENV / "bin" / "python"


def official_env_available() -> bool:
  """True when .venv-wosac exists and bin/setup_official finished in it (its stamp file is there)."""
  return official_python().is_file() and os.access(official_python(), os.X_OK) and (VENV / ".setup-stamp").is_file()


def ensure_official_env(quiet: bool = True) -> tuple[bool, str]:
  """Runs bin/setup_official (seconds when already set up); returns (available, reason if not)."""
  if not SETUP.is_file():
    return False, f"{SETUP} is missing"
  try:
    p = subprocess.run([str(SETUP)], capture_output=quiet, text=True, timeout=1800)
  except (OSError, subprocess.TimeoutExpired) as e:
    return False, f"bin/setup_official failed to run ({e})"
  if p.returncode != 0:
    tail = " ".join((p.stderr or "").strip().splitlines()[-1:]) if quiet else ""
    return False, f"bin/setup_official exited {p.returncode}: {tail}"
  return (True, "") if official_env_available() else (False, f"{VENV} missing after bin/setup_official")


def _scenario_index(paths: Sequence[str], wanted: set[str]) -> dict[str, tuple[bytes, np.ndarray]]:
  """scenario_id -> (serialized Scenario, sim-agent ids) for the wanted ids found in `paths`."""
  from waymo_open_dataset.protos import scenario_pb2

  found = {}
  for path in paths:
    for i, data in enumerate(tfrecord.read_tfrecord(path)):
      sc = scenario_pb2.Scenario()
      try:
        sc.ParseFromString(data)
      except Exception as e:  # protobuf DecodeError
        raise UserError(f"{path} record {i}: not a Scenario proto ({e})") from None
      sid = sc.scenario_id
      if sid not in wanted or sid in found:
        continue
      cur = sc.current_time_index
      ids = np.asarray([t.id for t in sc.tracks if len(t.states) > cur and t.states[cur].valid], np.int64)
      found[sid] = (data, ids)
  return found


def _pump(stream, q, k):
  for line in stream:
    q.put((k, line.rstrip("\n")))
  q.put((k, None))


def _run_workers(scenario_tfrecords: Sequence[str], rollouts_npz: str, config_name: str, workers: int,
                 scenario_ids, strict: bool, progress: bool) -> tuple[dict, dict]:
  if config_name not in CONFIGS:
    raise UserError(f"--config: unknown WOSAC config {config_name!r} (want 2025 or 2024)")
  if isinstance(scenario_tfrecords, (str, os.PathLike)):
    scenario_tfrecords = [scenario_tfrecords]
  paths = [os.fspath(p) for p in scenario_tfrecords]
  if not paths:
    raise UserError("scenarios: no scenario files given")
  ro = load_rollouts_npz(rollouts_npz)
  sids = [str(s) for s in ro["scenario_id"]]
  if scenario_ids is None:
    chosen = list(dict.fromkeys(sids))
  else:
    chosen = list(dict.fromkeys(str(s) for s in scenario_ids))
    lost = [s for s in chosen if s not in sids]
    if lost:
      raise UserError(f"{rollouts_npz}: no rollouts for scenario {lost[0]}")
  found = _scenario_index(paths, set(chosen))
  lost = [s for s in chosen if s not in found]
  if lost:
    more = f" (and {len(lost) - 1} more)" if len(lost) > 1 else ""
    raise UserError(f"scenario {lost[0]} of {rollouts_npz} is not in the scenario files{more}")
  first_row = {}
  for i, s in enumerate(sids):
    first_row.setdefault(s, i)
  rows = np.asarray([first_row[s] for s in chosen])
  sub = {k: ro[k][rows] for k in (*ROLLOUT_KEYS, "object_id", "scenario_id")}
  validate_rollouts(sub, {s: found[s][1] for s in chosen}, n_rollouts=32 if strict else None,
                    require_all=False, where=os.fspath(rollouts_npz))

  if not official_env_available():
    raise UserError(f"{VENV}: the official evaluator environment is missing; run bin/setup_official")
  n_work = max(1, min(int(workers), len(chosen)))
  threads = max(1, (os.cpu_count() or 2) // n_work)
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", PYTHONNOUSERSITE="1")
  env.pop("PYTHONPATH", None)
  results, timings = {}, {}
  with tempfile.TemporaryDirectory(prefix="wosac-official-") as tmp:
    procs, logs, outs = [], [], []
    q: queue.Queue = queue.Queue()
    for k in range(n_work):
      part = [i for i in range(len(chosen)) if i % n_work == k]
      d = Path(tmp) / f"w{k}"
      d.mkdir()
      tfrecord.write_tfrecord(d / "scenarios.tfrecord", [found[chosen[i]][0] for i in part])
      save_rollouts_npz(str(d / "rollouts.npz"), {key: v[part] for key, v in sub.items()})
      cmd = [str(official_python()), str(WORKER), "--scenarios", str(d / "scenarios.tfrecord"),
             "--rollouts", str(d / "rollouts.npz"), "--config", config_name, "--out", str(d / "out.json"),
             "--timings", str(d / "timings.json"), "--threads", str(threads)] + (["--strict"] if strict else [])
      log = open(d / "stderr.log", "w")
      p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=tmp)
      threading.Thread(target=_pump, args=(p.stdout, q, k), daemon=True).start()
      procs.append(p)
      logs.append(log)
      outs.append(d)
    bar = tqdm(total=len(chosen), desc="official WOSAC", unit="scenario", disable=not progress, file=sys.stderr)
    open_streams = n_work
    try:
      while open_streams:
        k, line = q.get()
        if line is None:
          open_streams -= 1
        elif line.startswith("@done "):
          bar.update(1)
      for p in procs:
        p.wait()
    except BaseException:
      for p in procs:
        if p.poll() is None:
          p.kill()
      raise
    finally:
      bar.close()
      for log in logs:
        log.close()
    for p, d in zip(procs, outs):
      if p.returncode != 0:
        text = (d / "stderr.log").read_text(errors="replace").strip().splitlines()
        mine = [l[len(_ERROR_PREFIX):] for l in text if l.startswith(_ERROR_PREFIX)]
        if mine:
          raise UserError(mine[-1])
        raise RuntimeError(f"official worker exited {p.returncode}: " + " | ".join(text[-5:]))
      results.update(json.loads((d / "out.json").read_text()))
      timings.update(json.loads((d / "timings.json").read_text()))
  return {s: results[s] for s in chosen}, {s: timings[s] for s in chosen}


def run_official(scenario_tfrecords: list[str], rollouts_npz: str, config_name: str = "2025", workers: int = 2,
                 scenario_ids=None, strict: bool = True, progress: bool = True) -> dict[str, dict[str, float]]:
  """The official WOSAC metrics per scenario: {scenario_id: {SimAgentMetrics field: value}}.

  Args:
    scenario_tfrecords: TFRecord files of Scenario protos (they may hold more scenarios than needed).
    rollouts_npz: rollouts in the project's `.npz` layout.
    config_name: "2025" (challenge_2025_sim_agents_config) or "2024" (challenge_2024_config).
    workers: parallel worker processes (the scenarios are split round-robin).
    scenario_ids: evaluate only these (default: every scenario of the npz).
    strict: require 32 rollouts and run the official `validate_scenario_rollouts` (False: any R).
  Raises `UserError` (one line) for missing scenarios, invalid rollouts or a missing .venv-wosac.
  """
  return _run_workers(scenario_tfrecords, rollouts_npz, config_name, workers, scenario_ids, strict, progress)[0]


def time_official(scenario_tfrecords: list[str], rollouts_npz: str, config_name: str = "2025",
                  scenario_ids=None, workers: int = 1, progress: bool = False,
                  ) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
  """Times the official code per scenario: (metrics, {scenario_id: {"wall_s", "cpu_s"}}).

  The time covers `metrics.compute_scenario_metrics_for_bundle` alone (features of the log and every
  rollout plus the likelihoods), not TF start-up or proto building. Use workers=1 for a clean number;
  with W workers each one gets cpu_count // W TF threads.
  """
  return _run_workers(scenario_tfrecords, rollouts_npz, config_name, workers, scenario_ids, False, progress)
