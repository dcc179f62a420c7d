"""Tiny policy set-ups for tests (nano preset at test sizes, a small kinematic vocabulary)."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.models import policy as pol
from decompgail_jax.models.presets import ModelConfig, model_config
from decompgail_jax.tokens import agent as ta
from decompgail_jax.tokens import map as tm
from decompgail_jax.tokens import vocab as tv
from decompgail_jax.tokens.config import tokens_config


@dataclasses.dataclass(frozen=True)
class TinySetup:
  """A nano policy at test sizes plus the inputs of one dummy scene."""
  cfg: ModelConfig
  model: pol.SmartPolicy
  params: dict
  table: ta.VocabTable
  scene: object
  tokens: ta.AgentTokens
  map_tokens: tm.MapTokens
  agents: pol.AgentInputs


@functools.lru_cache(maxsize=4)
def small_vocab(vocab_size: int = 32, seed: int = 2) -> tv.Vocab:
  cfg = tokens_config()
  cfg.vocab_size = vocab_size
  cfg.seed = seed
  return tv.synthetic_vocab(cfg, 3000)


def tiny_setup(num_agents: int = 6, num_real_agents: int = 5, num_map: int = 24, vocab_size: int = 32,
               seed: int = 0, **overrides) -> TinySetup:
  cfg = dataclasses.replace(ModelConfig.from_config(model_config("nano")), vocab_size=vocab_size, **overrides)
  table = ta.vocab_table(small_vocab(vocab_size))
  scene = dummy_scene(np.random.default_rng(seed), max_agents=num_agents, max_map_tokens=num_map,
                      num_real_agents=num_real_agents)
  tokens = jax.jit(ta.tokenize_scene)(scene, table)
  mt = tm.map_tokens(scene)
  agents = pol.agent_inputs(tokens, table, jnp.asarray(scene.agent_shape))
  model = pol.SmartPolicy(cfg)
  params = pol.fast_init(model, seed, mt, agents)
  return TinySetup(cfg, model, params, table, scene, tokens, mt, agents)
