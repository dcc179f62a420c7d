"""CAT-K SMART weights -> our parameter tree (smart_catk.md 6; CAT-K `SMARTDecoder`'s state dict).

  cfg = catk_model_config(decoder_config)             # CAT-K's model_config.decoder -> ModelConfig
  params = convert_state_dict(state_dict, cfg, fresh)  # {name: np.ndarray} -> our "params" tree

The state dict is plain numpy (a Lightning `.ckpt` is read in CAT-K's own environment by
`tools/catk_ckpt_to_npz.py`, which `bin/import_catk --catk-python` runs). Names may carry Lightning's "encoder." prefix. Strict both ways: a CAT-K tensor with no home
or one of ours left unfilled is an error naming it, and so is a shape that does not match. Our value
head has no CAT-K counterpart and keeps `fresh`'s values.
"""
from __future__ import annotations

from typing import Mapping

import flax
import flax.traverse_util
import numpy as np

from decompgail_jax.models.presets import ModelConfig

SHIFT = 5  # CAT-K's token length in 10 Hz steps: time_span / SHIFT is the temporal window in tokens
OURS_ONLY = ("agent_decoder", "value_head")  # parameter subtrees with no CAT-K counterpart

# CAT-K's radius graphs have no neighbour cap that binds except the map graph's 100. Ours are top-k
# within the radius: these caps bind for < 1 % of targets on WOMD-shaped scenes (presets.py).
CATK_K = {"k_map_map": 100, "k_map_agent": 256, "k_agent_agent": 64}


class CatkWeightError(ValueError):
  """A state dict that does not fit the configured model (the message names the tensor)."""


def catk_model_config(decoder: Mapping, **overrides) -> ModelConfig:
  """Our `ModelConfig` for CAT-K's `model_config.decoder` (hidden_dim, num_heads, head_dim,
  num_map_layers, num_agent_layers, pl2pl / pl2a / a2a_radius, time_span, num_freq_bands, dropout,
  hist_drop_prob; n_token_agent if given), with SMART's map templates and CAT-K's motion quirk."""
  d = dict(decoder)
  need = ("hidden_dim", "num_heads", "head_dim", "num_map_layers", "num_agent_layers", "pl2pl_radius",
          "pl2a_radius", "a2a_radius", "num_freq_bands")
  missing = [k for k in need if k not in d]
  if missing:
    raise CatkWeightError(f"CAT-K decoder config lacks {', '.join(missing)}")
  span = d.get("time_span") or d.get("num_historical_steps", 11)
  fields = dict(
      name="catk", hidden_dim=int(d["hidden_dim"]), num_heads=int(d["num_heads"]), head_dim=int(d["head_dim"]),
      num_freq_bands=int(d["num_freq_bands"]), num_map_layers=int(d["num_map_layers"]),
      num_agent_layers=int(d["num_agent_layers"]), vocab_size=int(d.get("n_token_agent", 2048)),
      pl2pl_radius=float(d["pl2pl_radius"]), pl2a_radius=float(d["pl2a_radius"]),
      a2a_radius=float(d["a2a_radius"]), time_window=int(span) // SHIFT,
      dropout=float(d.get("dropout", 0.1)), hist_drop_prob=float(d.get("hist_drop_prob", 0.1)),
      map_tokens="templates", motion_feature="catk", **CATK_K)
  fields.update(overrides)
  return ModelConfig(**fields)


def _linear(src: str) -> dict:
  return {"kernel": (f"{src}.weight", True), "bias": (f"{src}.bias", False)}


def _norm(src: str) -> dict:
  return {"scale": (f"{src}.weight", False), "bias": (f"{src}.bias", False)}


def _mlp_layer(src: str) -> dict:
  """Linear -> LN -> ReLU -> Linear; `layers.MLPLayer` builds its output layer first, so that one is Dense_0."""
  return {"Dense_1": _linear(f"{src}.mlp.0"), "LayerNorm_0": _norm(f"{src}.mlp.1"), "Dense_0": _linear(f"{src}.mlp.3")}


def _mlp_embedding(src: str) -> dict:  # Linear -> LN -> ReLU -> Linear -> LN -> ReLU -> Linear
  return {"Dense_0": _linear(f"{src}.mlp.0"), "LayerNorm_0": _norm(f"{src}.mlp.1"),
          "Dense_1": _linear(f"{src}.mlp.3"), "LayerNorm_1": _norm(f"{src}.mlp.4"), "Dense_2": _linear(f"{src}.mlp.6")}


def _fourier(src: str, n: int) -> dict:
  """Per-input MLPs are stacked on a leading axis of n in ours (w1 [n, 2F+1, H] ...)."""
  per = lambda part, leaf, t: ([f"{src}.mlps.{i}.{part}.{leaf}" for i in range(n)], t)
  return {"freqs": (f"{src}.freqs.weight", False),
          "w1": per(0, "weight", True), "b1": per(0, "bias", False),
          "ln_scale": per(1, "weight", False), "ln_bias": per(1, "bias", False),
          "w2": per(3, "weight", True), "b2": per(3, "bias", False),
          "LayerNorm_0": _norm(f"{src}.to_out.0"), "Dense_0": _linear(f"{src}.to_out.2")}


def _attention(src: str, bipartite: bool) -> dict:
  out = {"q": _linear(f"{src}.to_q"), "k": {"kernel": (f"{src}.to_k.weight", True)}, "v": _linear(f"{src}.to_v"),
         "k_r": {"kernel": (f"{src}.to_k_r.weight", True)}, "v_r": _linear(f"{src}.to_v_r"),
         "self": _linear(f"{src}.to_s"), "gate": _linear(f"{src}.to_g"), "out": _linear(f"{src}.to_out"),
         "ff1": _linear(f"{src}.ff_mlp.0"), "ff2": _linear(f"{src}.ff_mlp.3"),
         "ln_dst": _norm(f"{src}.attn_prenorm_x_dst"), "ln_r": _norm(f"{src}.attn_prenorm_r"),
         "ln_post": _norm(f"{src}.attn_postnorm"), "ln_ff_pre": _norm(f"{src}.ff_prenorm"),
         "ln_ff_post": _norm(f"{src}.ff_postnorm")}
  if bipartite:
    out["ln_src"] = _norm(f"{src}.attn_prenorm_x_src")
  return out


def _stacked(layer_map, num: int) -> dict:
  """layer_map(l) (one layer's mapping) for l < num, as one mapping whose leaves stack the layers'
  tensors on a leading axis (our scanned decoder blocks)."""
  def walk(per_layer):
    first = per_layer[0]
    if isinstance(first, dict):
      return {k: walk([t[k] for t in per_layer]) for k in first}
    return ([t[0] for t in per_layer], first[1])
  return walk([layer_map(l) for l in range(num)])


def name_map(cfg: ModelConfig) -> dict:
  """Our parameter path -> (CAT-K name or list of names to stack, transpose?), as a nested dict."""
  Lm, La = cfg.num_map_layers, cfg.num_agent_layers
  m, a = "map_encoder", "agent_encoder"
  map_enc = {"shape_emb": _mlp_embedding(f"{m}.token_emb"),
             "point_type_emb": {"embedding": (f"{m}.type_pt_emb.weight", False)},
             "pl_type_emb": {"embedding": (f"{m}.polygon_type_emb.weight", False)},
             "light_emb": {"embedding": (f"{m}.light_pl_emb.weight", False)},
             "r_map_map": _fourier(f"{m}.r_pt2pt_emb", 3)}
  for l in range(Lm):
    map_enc[f"map_attn_{l}"] = _attention(f"{m}.pt2pt_layers.{l}", bipartite=False)
  blocks = {"temporal_attn": _stacked(lambda l: _attention(f"{a}.t_attn_layers.{l}", False), La),
            "map_agent_attn": _stacked(lambda l: _attention(f"{a}.pt2a_attn_layers.{l}", True), La),
            "agent_agent_attn": _stacked(lambda l: _attention(f"{a}.a2a_attn_layers.{l}", False), La)}
  dec = {f"token_emb_{t}": _mlp_embedding(f"{a}.token_emb_{t}") for t in ("veh", "ped", "cyc")}
  dec.update({"type_emb": {"embedding": (f"{a}.type_a_emb.weight", False)}, "shape_emb": _mlp_layer(f"{a}.shape_emb"),
              "motion_emb": _fourier(f"{a}.x_a_emb", 2), "fusion": _mlp_embedding(f"{a}.fusion_emb"),
              "r_temporal": _fourier(f"{a}.r_t_emb", 4), "r_map_agent": _fourier(f"{a}.r_pt2a_emb", 3),
              "r_agent_agent": _fourier(f"{a}.r_a2a_emb", 3), "blocks": blocks,
              "token_head": _mlp_layer(f"{a}.token_predict_head")})
  return {"map_encoder": map_enc, "agent_decoder": dec}


def _aliases(cfg: ModelConfig) -> list[tuple[str, str]]:
  """(x_src, x_dst) LayerNorm names of the self-attention layers: one module under two names in CAT-K."""
  layers = [f"map_encoder.pt2pt_layers.{l}" for l in range(cfg.num_map_layers)]
  for kind in ("t_attn_layers", "a2a_attn_layers"):
    layers += [f"agent_encoder.{kind}.{l}" for l in range(cfg.num_agent_layers)]
  return [(f"{n}.attn_prenorm_x_src.{p}", f"{n}.attn_prenorm_x_dst.{p}") for n in layers for p in ("weight", "bias")]


def strip_prefix(state_dict: Mapping[str, np.ndarray]) -> dict:
  """The decoder's own names: Lightning's "encoder." prefix removed where present."""
  return {k[len("encoder."):] if k.startswith("encoder.") else k: np.asarray(v) for k, v in state_dict.items()}


def convert_state_dict(state_dict: Mapping[str, np.ndarray], cfg: ModelConfig, fresh: dict) -> dict:
  """Our "params" tree (float32 numpy) from CAT-K's state dict; `fresh` (our init, same cfg) gives
  the structure, the expected shapes and the value head."""
  sd = strip_prefix(state_dict)
  used = set()
  for src, dst in _aliases(cfg):  # self-attention: x_src and x_dst are the same tensor
    if src in sd and dst in sd and not np.array_equal(sd[src], sd[dst]):
      raise CatkWeightError(f"{src} differs from {dst}; CAT-K's self-attention shares one LayerNorm")
    used.add(src)
  want = flax.traverse_util.flatten_dict(flax.core.unfreeze(fresh))
  mapping = flax.traverse_util.flatten_dict(name_map(cfg), is_leaf=lambda _, v: isinstance(v, tuple))

  def take(name: str, transpose: bool) -> np.ndarray:
    if name not in sd:
      raise CatkWeightError(f"CAT-K tensor {name} missing from the checkpoint")
    used.add(name)
    v = np.asarray(sd[name], np.float32)
    return v.T if transpose else v

  out = {}
  for path, ref in want.items():
    key = "/".join(path)
    if path[:2] == OURS_ONLY:
      out[path] = np.asarray(ref, np.float32)
      continue
    if path not in mapping:
      raise CatkWeightError(f"our parameter {key} has no CAT-K counterpart")
    names, transpose = mapping[path]
    v = np.stack([take(n, transpose) for n in names]) if isinstance(names, list) else take(names, transpose)
    if v.shape != tuple(ref.shape):
      src = names if isinstance(names, str) else f"{names[0]} ..."
      raise CatkWeightError(f"CAT-K tensor {src} has shape {v.shape[::-1] if transpose else v.shape}; "
                            f"our {key} needs {tuple(ref.shape)} (model config mismatch?)")
    out[path] = v
  left = sorted(set(sd) - used)
  if left:
    raise CatkWeightError(f"{len(left)} CAT-K tensors have no home in our model, e.g. {left[0]}")
  return flax.traverse_util.unflatten_dict(out)
