"""Default data-layer settings: scene maxima, map-token splitting, cache format and loader knobs."""
from __future__ import annotations

import ml_collections


def default_data_config() -> ml_collections.ConfigDict:
  """The data settings for the synthetic world (real-WOMD sizes live in configs/data_womd.py).

  The `max_*` fields fix the shapes of every cached `Scene` (decompgail_jax/data/scene.py). The
  model-input maxima are caps (agents: an error, map tokens: nearest-to-the-SDC first), the
  metric maxima (edge / lane points, signal lanes) are hard limits: a scenario that needs more is
  skipped with a one-line error naming the field, since truncating would change the metrics.
  """
  c = ml_collections.ConfigDict()
  c.max_agents = 128            # A: sim agents (tracks valid at the current step); WOMD has <= 128 tracks
  c.max_map_tokens = 1024       # M: 3-point map pieces per scene
  c.max_edge_points = 4096      # E: road-edge points (distance_to_road_edge)
  c.max_lane_points = 4096      # N: surface-street lane points (traffic_light_violation)
  c.max_signal_lanes = 32       # L: signalised lanes in dynamic_map_states
  c.num_steps = 91              # T: every scene is padded to 91 steps (testing split: 11 real)
  c.current_index = 10          # the current step every scenario must have
  # Map-token splitting (smart_catk.md 2.4).
  c.map = ml_collections.ConfigDict()
  c.map.gap_m = 3.0             # break a polyline where consecutive points are further apart
  c.map.step_m = 0.5            # arc-length resampling step
  c.map.polygon_step_m = 1.0    # densification of crosswalk / speed-bump / driveway edges
  # ArrayRecord writer options: one record per chunk (random access), zstd (padding compresses away).
  c.array_record_options = "group_size:1,zstd:3"
  # Where the WOMD `scenario/` TFRecords of each split are (used when bin/preprocess has no --input).
  c.inputs = ml_collections.ConfigDict()
  c.inputs.training = ""
  c.inputs.validation = ""
  c.inputs.testing = ""
  # Loader: grain read threads and buffer, device-side prefetch depth, grain worker processes.
  c.loader = ml_collections.ConfigDict()
  c.loader.read_threads = 4
  c.loader.read_buffer = 16
  c.loader.device_prefetch = 2
  c.loader.worker_count = 0
  return c


def womd_data_config(root: str | None = None) -> ml_collections.ConfigDict:
  """Data settings for a real WOMD download (configs/data_womd.py): WOMD-sized maxima and the
  `ROOT/{training,validation,testing}` inputs of the download's `scenario/` folder."""
  import os
  c = default_data_config()
  c.max_agents = 128
  c.max_map_tokens = 4096
  c.max_edge_points = 32768
  c.max_lane_points = 32768
  c.max_signal_lanes = 64
  root = root or "/data/womd/uncompressed/scenario"
  for split in ("training", "validation", "testing"):
    c.inputs[split] = os.path.join(root, split)
  return c
