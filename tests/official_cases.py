"""Shared cases for the official-evaluator tests: synthetic scenarios, rollout kinds and ONE cached official run.

The official TensorFlow code takes seconds per scenario, so every official test module shares a single
`bridge.run_official` call over all cases: cached per process, and across the pytest-xdist workers of
one test run through a locked JSON file keyed by the run id and a hash of the inputs and the bridge code.
Skips (pytest.skip with the reason) only when .venv-wosac cannot be created.
"""
from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import tempfile

import numpy as np
import pytest

from decompgail_jax.data.tfrecord import write_tfrecord
from decompgail_jax.official import bridge, scenes
from decompgail_jax.submission import save_rollouts_npz

# (case id, base scenario, rollout kind). Scenario "b" sits at a far origin, rotated (float32 casting).
BASES = {"a": dict(seed=0), "b": dict(seed=1, origin=(1234.5, -3456.7), rotation=0.6)}
CASES = (("a", "log"), ("b", "log"), ("a", "adversarial"), ("b", "adversarial"), ("a", "constant_velocity"),
         ("b", "noisy"))
KINDS = {"log": scenes.log_replay, "constant_velocity": scenes.constant_velocity,
         "noisy": lambda scs: scenes.noisy(scs, seed=3), "adversarial": scenes.adversarial}


def case_id(base: str, kind: str) -> str:
  return f"syn-{base}-{kind}"


@functools.lru_cache(maxsize=None)
def case_data():
  """(tfrecord path, rollouts npz path, {case id: parsed Scenario}, merged rollout dict) for all CASES."""
  d = tempfile.mkdtemp(prefix="wosac-cases-")
  protos, parsed, parts = [], {}, []
  for base, kind in CASES:
    p = scenes.make_scenario(case_id(base, kind), **BASES[base])
    protos.append(p)
    sc = scenes.parse_all([p])[0]
    parsed[case_id(base, kind)] = sc
    parts.append(KINDS[kind]([sc]))
  A = max(r["object_id"].shape[1] for r in parts)
  merged = {}
  for k in ("x", "y", "z", "heading"):
    merged[k] = np.concatenate([np.pad(r[k], ((0, 0), (0, 0), (0, A - r[k].shape[2]), (0, 0))) for r in parts])
  merged["object_id"] = np.concatenate([np.pad(r["object_id"], ((0, 0), (0, A - r["object_id"].shape[1])),
                                               constant_values=-1) for r in parts])
  merged["scenario_id"] = np.concatenate([r["scenario_id"] for r in parts])
  tfr = os.path.join(d, "scenarios.tfrecord")
  write_tfrecord(tfr, [p.SerializeToString() for p in protos])
  npz = os.path.join(d, "rollouts.npz")
  save_rollouts_npz(npz, merged)
  return tfr, npz, parsed, merged


def _digest(config_name: str) -> str:
  tfr, _, _, merged = case_data()
  h = hashlib.sha256(config_name.encode())
  with open(tfr, "rb") as f:
    h.update(f.read())
  for k in sorted(merged):
    h.update(k.encode() + np.ascontiguousarray(merged[k]).tobytes())
  for src in (bridge.WORKER, bridge.__file__):
    with open(src, "rb") as f:
      h.update(f.read())
  return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def _official(config_name: str):
  ok, why = bridge.ensure_official_env()
  if not ok:
    return None, why
  tfr, npz, _, _ = case_data()
  run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
  path = os.path.join(tempfile.gettempdir(), f"decompgail-official-{run}-{_digest(config_name)}.json")
  with open(path + ".lock", "w") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)  # the other xdist worker waits for this run instead of repeating it
    if os.path.isfile(path):
      with open(path) as f:
        return json.load(f), ""
    res = bridge.run_official([tfr], npz, config_name=config_name, workers=2, progress=False)
    with open(path + ".tmp", "w") as f:
      json.dump(res, f)
    os.replace(path + ".tmp", path)
  return res, ""


def official_results(config_name: str = "2025") -> dict:
  """{case id: official SimAgentMetrics fields}; pytest.skip when the official env cannot be created."""
  res, why = _official(config_name)
  if res is None:
    pytest.skip(f"official WOSAC evaluator unavailable: {why}")
  return res
