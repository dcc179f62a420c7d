"""The WOSAC 2025 metrics config for benchmarks on hosts without `waymo_open_dataset` (a GPU host's
own Python, say): `load_config("2025")` where the package is installed, else a copy of its numbers
(tests/test_benchmark_accelerator.py checks the copy against the package)."""
from __future__ import annotations

import numpy as np

from decompgail_jax.metrics.config import FEATURE_NAMES, FeatureConfig, MetricsConfig

_f = lambda v: float(np.float32(v))  # the proto stores float32
# name: (estimator, min, max, bins, pseudocount, independent timesteps, weight), challenge_2025_sim_agents_config
_COPY_2025 = {
    "linear_speed": ("histogram", 0.0, 25.0, 10, 0.1, True, 0.05),
    "linear_acceleration": ("histogram", -12.0, 12.0, 11, 0.1, True, 0.05),
    "angular_speed": ("histogram", -0.628, 0.628, 11, 0.1, True, 0.05),
    "angular_acceleration": ("histogram", -3.14, 3.14, 11, 0.1, True, 0.05),
    "distance_to_nearest_object": ("histogram", -5.0, 40.0, 10, 0.1, True, 0.1),
    "collision_indication": ("bernoulli", -0.5, 1.5, 2, 0.001, False, 0.25),
    "time_to_collision": ("histogram", 0.0, 5.0, 10, 0.1, True, 0.1),
    "distance_to_road_edge": ("histogram", -20.0, 40.0, 10, 0.1, True, 0.05),
    "offroad_indication": ("bernoulli", -0.5, 1.5, 2, 0.001, False, 0.25),
    "traffic_light_violation": ("bernoulli", -0.5, 1.5, 2, 0.001, False, 0.05),
}


def copy_2025() -> MetricsConfig:
  return MetricsConfig(name="2025", features=tuple(
      FeatureConfig(name=n, estimator=e, min_val=_f(lo), max_val=_f(hi), num_bins=b, pseudocount=_f(a),
                    independent_timesteps=ind, aggregate_objects=False, weight=_f(w))
      for n in FEATURE_NAMES for e, lo, hi, b, a, ind, w in [_COPY_2025[n]]))


def metrics_config() -> tuple[MetricsConfig, str]:
  """(the 2025 config, where it came from: "waymo_open_dataset" or "copy")."""
  try:
    from decompgail_jax.metrics.config import load_config
    return load_config("2025"), "waymo_open_dataset"
  except ImportError:
    return copy_2025(), "copy"
