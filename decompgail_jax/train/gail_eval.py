"""GAIL's periodic evaluation: a fixed validation subset and the JAX WOSAC metrics of the policy's rollouts."""
from __future__ import annotations

import functools

import jax
import numpy as np

from decompgail_jax.data.loader import SceneLoader
from decompgail_jax.metrics import evaluate as ev
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.sim import rollout as rollout_lib
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.sim.driver import rollout_scenes
from decompgail_jax.sim.output import wosac_rollouts


@functools.lru_cache(maxsize=4)
def _eval_rollout_fn(model_cfg: ModelConfig, rcfg: RolloutConfig, mesh):
  return rollout_lib.make_rollout_fn(SmartPolicy(model_cfg), rcfg, mesh)


def load_eval_scenes(cache: str, num: int, batch: int) -> list:
  """The first `num` real scenes of a validation cache (numpy Scenes, a fixed subset)."""
  out = []
  for b in SceneLoader(cache, batch, train=False, device_put=False, read_threads=1, device_prefetch=0):
    for i in np.flatnonzero(np.asarray(b.mask)):
      out.append(jax.tree.map(lambda a, i=i: np.asarray(a[i]), b.scene))
      if len(out) >= num:
        return out
  return out


def evaluate_policy(params, spec_model: ModelConfig, rcfg: RolloutConfig, table, scenes: list, mesh, seed: int,
                    batch: int, threads: int = 1) -> dict[str, float]:
  """WOSAC metrics (JAX) of the policy's rollouts on `scenes`: {"eval/<field>": value}.

  threads: rollout batches at once (`sim.driver.rollout_scenes`; the same rollouts either way)."""
  n = mesh.size
  rolls = list(rollout_scenes(_eval_rollout_fn(spec_model, rcfg, mesh), params, table, [(s, None) for s in scenes],
                              max(n, (batch // n) * n), jax.random.key(seed), mesh=mesh, threads=threads,
                              convert=wosac_rollouts))
  res = ev.evaluate_rollouts(scenes, rolls, "2025", scenario_ids=[str(int(s.scenario_index)) for s in scenes])
  m = {f"eval/{k}": float(v) for k, v in res["aggregate"].items()}
  m.update({f"eval/{k}": float(v) for k, v in res["buckets"].items()})
  return m
