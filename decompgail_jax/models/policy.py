"""The SMART policy as one Linen module with pure `init` / `apply` and three entry points.

  model = SmartPolicy(ModelConfig.from_config(config.model))
  params = model.init(key, map_tokens, agent_inputs)                 # one scene; vmap for batches
  params = init_params(model, table, seed, scene)                    # the same from a Scene (jitted)
  mf = model.apply(params, map_tokens, method=SmartPolicy.encode_map)   # once per scene
  out = model.apply(params, mf, agent_inputs, method=SmartPolicy.forward)  # teacher forcing
  out, cache = model.apply(params, mf, cache, step_inputs, method=SmartPolicy.step)  # rollouts

Everything is per scene (no batch axis): callers `jax.vmap` over scenes with params unmapped.
Dropout / hist-drop run when `deterministic=False` and need `rngs={'dropout': key}`.
"""
from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from decompgail_jax.models.agent_decoder import (AgentDecoder, AgentInputs, AgentStepInputs, DecoderCache,
                                                 DecoderOutput, cache_from_output, init_cache)
from decompgail_jax.models.layers import numpy_init
from decompgail_jax.models.map_encoder import MapEncoder, MapFeatures
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.tokens.agent import AgentTokens, VocabTable, token_box_features, tokenize_scene
from decompgail_jax.tokens.map import MapTokens, map_tokens as scene_map_tokens

__all__ = ["SmartPolicy", "AgentInputs", "AgentStepInputs", "DecoderCache", "DecoderOutput", "MapFeatures",
           "agent_inputs", "step_inputs", "init_cache", "cache_from_output", "fast_init", "init_params", "param_shapes"]


class SmartPolicy(nn.Module):
  cfg: ModelConfig

  def setup(self):
    self.map_encoder = MapEncoder(self.cfg, name="map_encoder")
    self.decoder = AgentDecoder(self.cfg, name="agent_decoder")

  def __call__(self, map_tokens: MapTokens, agents: AgentInputs, deterministic: bool = True) -> DecoderOutput:
    """Map encoding + teacher-forced forward (the `init` entry point)."""
    return self.forward(self.encode_map(map_tokens, deterministic), agents, deterministic)

  def encode_map(self, map_tokens: MapTokens, deterministic: bool = True) -> MapFeatures:
    """Map features f32 [M, H] (with the tokens' poses and mask); run once per scene."""
    return self.map_encoder(map_tokens, deterministic)

  def forward(self, map_feats: MapFeatures, agents: AgentInputs, deterministic: bool = True) -> DecoderOutput:
    """Teacher-forced over T token steps: logits [A, T, V] (position t -> token t+1), values, features."""
    return self.decoder(map_feats, agents, deterministic)

  def step(self, map_feats: MapFeatures, cache: DecoderCache, new: AgentStepInputs,
           deterministic: bool = True) -> tuple[DecoderOutput, DecoderCache]:
    """One incremental token step: logits [A, V], value [A], features [L, A, H], and the new cache."""
    return self.decoder.step(map_feats, cache, new, deterministic)


def agent_inputs(tokens: AgentTokens, table: VocabTable, shape, pos=None, heading=None, valid=None,
                 idx=None) -> AgentInputs:
  """Decoder inputs from tokenized agents (defaults) or from rolled-out poses / indices [A, T]."""
  idx = tokens.idx if idx is None else idx
  t = jnp.broadcast_to(tokens.agent_type[:, None], idx.shape)
  return AgentInputs(pos=tokens.pos if pos is None else pos, heading=tokens.heading if heading is None else heading,
                     valid=tokens.valid if valid is None else valid, token_box=token_box_features(table, t, idx),
                     agent_type=tokens.agent_type, shape=shape.astype(jnp.float32))


def step_inputs(table: VocabTable, agent_type, idx, pos, heading, valid) -> AgentStepInputs:
  """One step's inputs: the chosen token idx [A] (ending at pos [A, 2], heading [A]) and validity [A]."""
  return AgentStepInputs(pos=pos, heading=heading, valid=valid, token_box=token_box_features(table, agent_type, idx))


def param_shapes(model: SmartPolicy, map_tokens: MapTokens, agents: AgentInputs) -> dict:
  """The parameter tree's shapes (`jax.eval_shape` of `init`, nothing computed)."""
  return jax.eval_shape(lambda k, m, a: model.init(k, m, a)["params"], jax.random.key(0), map_tokens, agents)


def fast_init(model: SmartPolicy, seed: int, map_tokens: MapTokens, agents: AgentInputs) -> dict:
  """Parameters with `model.init`'s structure and distributions, drawn with numpy from `seed`.

  `model.init` under jit spends tens of seconds compiling ~200 random-number kernels on CPU; this
  only traces shapes (`jax.eval_shape`) and is ready in about a second. Not bitwise equal to
  `model.init` (different generator); deterministic given the seed.
  """
  return numpy_init(jax.eval_shape(model.init, jax.random.key(0), map_tokens, agents), seed)


def init_params(model: SmartPolicy, table: VocabTable, key, scene, heading_threshold: float = 1.5) -> dict:
  """`model.init`'s "params" from typed `key` (or an int seed) on one unbatched `scene`.

  Only the scene's shapes matter (a zero scene serves); callable inside jit (e.g. with out_shardings).
  """
  if not isinstance(key, jax.Array):
    key = jax.random.key(int(key))
  return _init_program(model, float(heading_threshold), key, scene, table)


@functools.partial(jax.jit, static_argnums=(0, 1))  # jitted: an eager Flax init dispatches (and compiles) every op
def _init_program(model, heading_threshold, key, scene, table):
  tokens = tokenize_scene(scene, table, heading_threshold)
  return model.init({"params": key}, scene_map_tokens(scene, table.map_templates), agent_inputs(tokens, table, scene.agent_shape))["params"]
