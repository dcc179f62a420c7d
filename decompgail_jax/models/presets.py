"""Model presets (`model_config(name)`: nano / mini / tiny, smart_catk.md 6.4) and the frozen
`ModelConfig` the Flax modules take.

Neighbour counts K replace the reference's radius graphs: each target attends to its K nearest
sources inside the radius (masked), so memory is O(A x T x K).
"""
from __future__ import annotations

import dataclasses

import ml_collections

from decompgail_jax.configlib import dataclass_from
from decompgail_jax.models.layers import check_attention, rel_pose_table

MAP_TOKEN_FORMS = ("points", "templates")  # `ModelConfig.map_tokens`: the first is the default
MOTION_FEATURES = ("masked", "catk")  # `ModelConfig.motion_feature`

PRESETS = {
    # name: (hidden, heads, head_dim, map layers, agent blocks, pl2pl, pl2a, a2a radius (m), window tokens,
    #        K map-map, K map->agent, K agent-agent)
    "nano": (64, 4, 8, 2, 4, 10.0, 20.0, 20.0, 4, 48, 128, 16),
    # mini / tiny K: caps bind for < 1 % of targets on WOMD-shaped scenes (synthetic, tiles=3: ~2200 map
    # pieces, 64 sim agents; neighbours.py): map-map max 57, map->agent p99 231 (256: 0.4 %), a2a p99 39-46.
    "mini": (128, 4, 8, 2, 4, 10.0, 30.0, 60.0, 6, 64, 256, 48),
    "tiny": (128, 8, 16, 3, 6, 10.0, 30.0, 60.0, 6, 64, 256, 48),
}


def model_config(name: str = "tiny") -> ml_collections.ConfigDict:
  """The preset's hyperparameters as a ConfigDict (fields of `ModelConfig`)."""
  if name not in PRESETS:
    raise ValueError(f"unknown model preset {name!r} (choose from {sorted(PRESETS)})")
  h, nh, hd, ml, al, r_mm, r_ma, r_aa, win, k_mm, k_ma, k_aa = PRESETS[name]
  return ml_collections.ConfigDict(dataclasses.asdict(ModelConfig(
      name=name, hidden_dim=h, num_heads=nh, head_dim=hd, num_map_layers=ml, num_agent_layers=al,
      pl2pl_radius=r_mm, pl2a_radius=r_ma, a2a_radius=r_aa, time_window=win,
      k_map_map=k_mm, k_map_agent=k_ma, k_agent_agent=k_aa)))


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Hyperparameters of the SMART policy (hashable, so it can be a Linen module attribute).

  time_window: temporal attention reaches back this many tokens (6 = 3 s; 4 for nano).
  dropout: attention-probability and FFN dropout (BC 0.1; the paper fine-tunes with 0).
  hist_drop_prob: fraction of (agent, step) nodes dropped from the temporal graph in training.
  mlp_embed_width: inner width of the MLP embeddings (hard-coded 128 in the reference).
  rel_table_points: grid points per input of the relative-pose (edge) Fourier embeddings, which are
    then read by cubic Hermite interpolation (`layers.hermite_lookup`); 0 evaluates them exactly
    per edge. Same parameters either way. Distances beyond the graph's radius are clamped (those
    edges are masked anyway); temporal distances beyond temporal_max_dist metres are clamped.
  attention: how `layers.GraphAttention` is evaluated, "associative" (fastest on CPU) or "per_edge"
    (per-edge keys and values: wide matmuls for an accelerator); same parameters and results.
  map_tokens: "points" (each piece's own 3 points, 6 numbers) or "templates" (SMART's: the nearest
    of the vocabulary's map templates, 22 numbers; `VocabTable.map_templates`, CAT-K checkpoints).
  motion_feature: the node input's 0.5 s displacement when the previous token is invalid: "masked"
    (zero) or "catk" (CAT-K's quirk P1: the previous pose counts as the origin, so |m| is the distance
    from the global origin; only for CAT-K checkpoints, it breaks SE(2) invariance).
  """
  name: str = "tiny"
  hidden_dim: int = 128
  num_heads: int = 8
  head_dim: int = 16
  num_freq_bands: int = 64
  num_map_layers: int = 3
  num_agent_layers: int = 6
  vocab_size: int = 2048
  num_agent_types: int = 3
  num_point_types: int = 10
  num_polygon_types: int = 4
  num_light_types: int = 5
  map_feature_dim: int = 6
  token_feature_dim: int = 8
  pl2pl_radius: float = 10.0
  pl2a_radius: float = 30.0
  a2a_radius: float = 60.0
  time_window: int = 6
  k_map_map: int = 32
  k_map_agent: int = 64
  k_agent_agent: int = 32
  dropout: float = 0.1
  hist_drop_prob: float = 0.1
  mlp_embed_width: int = 128
  rel_table_points: int = 1024
  temporal_max_dist: float = 150.0
  attention: str = "associative"
  map_tokens: str = "points"
  motion_feature: str = "masked"

  def __post_init__(self):
    check_attention(self.attention)
    for field, allowed in (("map_tokens", MAP_TOKEN_FORMS), ("motion_feature", MOTION_FEATURES)):
      if getattr(self, field) not in allowed:
        raise ValueError(f"model.{field}={getattr(self, field)!r}: choose from {', '.join(allowed)}")

  def rel_table(self, max_dist: float, steps: int = 0) -> tuple:
    """`layers.rel_pose_table` at this model's `rel_table_points`."""
    return rel_pose_table(self.rel_table_points, max_dist, steps)

  @classmethod
  def from_config(cls, cfg) -> "ModelConfig":
    """From a ConfigDict / dict with (a subset of) these fields; unknown fields are an error."""
    return dataclass_from(cls, cfg, name="model")
