"""The WOSAC metric configs (challenge textprotos shipped with `waymo_open_dataset`) as frozen dataclasses.

`load_config("2025")` / `load_config("2024")` parse the textproto with protobuf's `text_format` into
`SimAgentMetricsConfig` and keep the numbers the JAX code needs. The result is hashable, so it can be a
static argument of `jax.jit`.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.resources

import numpy as np

from decompgail_jax.errors import UserError

# The 10 likelihood features in the official order (metrics.py `_METRIC_FIELD_NAMES`).
FEATURE_NAMES = (
    "linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration",
    "distance_to_nearest_object", "collision_indication", "time_to_collision",
    "distance_to_road_edge", "offroad_indication", "traffic_light_violation",
)
BUCKETS = {
    "kinematic": FEATURE_NAMES[0:4],
    "interactive": FEATURE_NAMES[4:7],
    "map_based": FEATURE_NAMES[7:10],
}
CONFIG_FILES = {
    "2025": "challenge_2025_sim_agents_config.textproto",
    "2024": "challenge_2024_config.textproto",
}


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
  """One feature's estimator. Histogram fields are float32 values (as the proto stores them).

  estimator: "histogram" or "bernoulli"; bernoulli uses min -0.5, max 1.5, 2 bins (estimators.py).
  """
  name: str
  estimator: str
  min_val: float
  max_val: float
  num_bins: int
  pseudocount: float
  independent_timesteps: bool
  aggregate_objects: bool
  weight: float  # metametric_weight as float32, widened to a Python float.


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
  """All features of a challenge config, in `FEATURE_NAMES` order."""
  name: str
  features: tuple[FeatureConfig, ...]

  def feature(self, name: str) -> FeatureConfig:
    for f in self.features:
      if f.name == name:
        return f
    raise KeyError(name)

  @property
  def weights(self) -> dict[str, float]:
    return {f.name: f.weight for f in self.features}


def _f32(v) -> float:
  return float(np.float32(v))


def _feature_from_proto(name: str, fc) -> FeatureConfig:
  kind = fc.WhichOneof("estimator")
  if kind == "histogram":
    h = fc.histogram
    lo, hi, n, alpha = h.min_val, h.max_val, int(h.num_bins), h.additive_smoothing_pseudocount
  elif kind == "bernoulli":
    lo, hi, n, alpha = -0.5, 1.5, 2, fc.bernoulli.additive_smoothing_pseudocount
  else:
    raise UserError(f"metrics config: feature {name} uses estimator {kind!r}; only histogram and bernoulli are supported")
  if not fc.independent_timesteps and kind == "histogram":
    raise UserError(f"metrics config: feature {name} has independent_timesteps=false, which is not supported")
  if fc.aggregate_objects:
    raise UserError(f"metrics config: feature {name} has aggregate_objects=true (scenario gen), which is not supported")
  return FeatureConfig(name=name, estimator=kind, min_val=_f32(lo), max_val=_f32(hi), num_bins=n,
                       pseudocount=_f32(alpha), independent_timesteps=bool(fc.independent_timesteps),
                       aggregate_objects=bool(fc.aggregate_objects), weight=_f32(fc.metametric_weight))


def config_from_text(text: str, name: str = "custom") -> MetricsConfig:
  """Parses a `SimAgentMetricsConfig` textproto."""
  from google.protobuf import text_format
  from waymo_open_dataset.protos import sim_agents_metrics_pb2

  proto = sim_agents_metrics_pb2.SimAgentMetricsConfig()
  try:
    text_format.Parse(text, proto)
  except text_format.ParseError as e:
    raise UserError(f"metrics config {name}: cannot parse textproto ({e})") from None
  return MetricsConfig(name=name, features=tuple(_feature_from_proto(n, getattr(proto, n)) for n in FEATURE_NAMES))


@functools.lru_cache(maxsize=None)
def load_config(name: str = "2025") -> MetricsConfig:
  """The official 2025 (default) or 2024 sim-agents config, read from the installed waymo package."""
  name = str(name)
  if name not in CONFIG_FILES:
    raise UserError(f"--config: unknown metrics config {name!r} (choose from {', '.join(CONFIG_FILES)})")
  import waymo_open_dataset

  path = importlib.resources.files(waymo_open_dataset) / "wdl_limited" / "sim_agents_metrics" / CONFIG_FILES[name]
  try:
    text = path.read_text()
  except FileNotFoundError:
    raise FileNotFoundError(f"{path}: metrics config file missing from the waymo_open_dataset package") from None
  return config_from_text(text, name=name)
