"""Metric-ready scenes from parsed scenarios, via the project's preprocessing (`scene_from_scenario`).

The padding is sized to each scenario (so no cap can reject or truncate it); `evaluate_rollouts` then
fits all scenes to common bucketed sizes. Falls back to `scene_builder.metric_scene` only when the
preprocessing module is unavailable.
"""
from __future__ import annotations

from decompgail_jax.data.scenario import Scenario
from decompgail_jax.data.scene import Scene
from decompgail_jax.metrics.scene_builder import metric_scene, metric_sizes


def scene_for_metrics(sc: Scenario) -> Scene:
  """A numpy `Scene` of `sc` whose metric fields are exactly sized (model map tokens kept minimal)."""
  try:
    from decompgail_jax.data import config as data_config
    from decompgail_jax.data import preprocess
  except ImportError:
    return metric_scene(sc)
  size = metric_sizes(sc)
  cfg = data_config.default_data_config()
  cfg.max_agents = max(size["agents"], 1)
  cfg.max_edge_points = max(size["edge_points"], 2)
  cfg.max_lane_points = max(size["lane_points"], 2)
  cfg.max_signal_lanes = max(size["signal_lanes"], 1)
  cfg.max_map_tokens = 1
  cfg.current_index = sc.current_time_index
  return preprocess.scene_from_scenario(sc, cfg)
