"""Small, fast policy set-ups for tests and benchmarks.

  table = kinematic_table(64)                                  # a VocabTable, no clustering
  model, params = init_policy(model_cfg("nano", vocab_size=64), table, scene)   # model.init's params
  s = tiny_setup()                     # nano at test sizes, numpy-drawn params, one dummy scene's inputs

`kinematic_table` draws V constant-speed / constant-yaw-rate snippets per type (token 0 = stand
still) without clustering, so any V is instant; the shapes match a real vocabulary's.
"""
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

BOX_SIZE = ((4.8, 2.0), (1.0, 1.0), (2.0, 1.0))  # canonical (length, width): vehicle, pedestrian, cyclist
MAX_SPEED = (20.0, 2.5, 8.0)


def kinematic_table(vocab_size: int, seed: int = 0) -> ta.VocabTable:
  """A `VocabTable` [3, V, 6, 3] of constant speed / yaw-rate 0.5 s snippets (token 0 stands still)."""
  rng = np.random.default_rng(seed)
  speed = rng.uniform(0.0, 1.0, (3, vocab_size)) * np.asarray(MAX_SPEED)[:, None]
  yaw = rng.uniform(-0.6, 0.6, (3, vocab_size))
  speed[:, 0] = 0.0
  yaw[:, 0] = 0.0
  th = yaw[..., None] * np.arange(6) * 0.1  # [3, V, 6]
  step = speed[..., None] * 0.1
  x = np.concatenate([np.zeros((3, vocab_size, 1)), np.cumsum(np.cos(th[..., :-1]) * step, -1)], -1)
  y = np.concatenate([np.zeros((3, vocab_size, 1)), np.cumsum(np.sin(th[..., :-1]) * step, -1)], -1)
  traj = np.stack([x, y, th], -1).astype(np.float32)
  return ta.vocab_table_from_np(traj, np.asarray(BOX_SIZE, np.float32))


@functools.lru_cache(maxsize=4)
def small_vocab(vocab_size: int = 32, seed: int = 2) -> tv.Vocab:
  """A clustered synthetic `Vocab` of `vocab_size` tokens (cached: the clustering takes a moment)."""
  cfg = tokens_config()
  cfg.vocab_size = vocab_size
  cfg.seed = seed
  return tv.synthetic_vocab(cfg, 3000)


def model_cfg(preset: str = "nano", **overrides) -> ModelConfig:
  """A preset's `ModelConfig` with field overrides (e.g. vocab_size=64, num_agent_layers=2)."""
  d = model_config(preset)
  for k, v in overrides.items():
    d[k] = v
  return ModelConfig.from_config(d)


def init_policy(mcfg: ModelConfig, table: ta.VocabTable, scene, seed: int = 0):
  """(SmartPolicy, params) initialised by `model.init` on one unbatched `scene`."""
  model = pol.SmartPolicy(mcfg)
  return model, pol.init_params(model, table, seed, scene)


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


def tiny_setup(num_agents: int = 6, num_real_agents: int = 5, num_map: int = 24, vocab_size: int = 32,
               seed: int = 0, **overrides) -> TinySetup:
  """Nano with `overrides`, params drawn by `fast_init` (numpy: no init compile), on a dummy scene."""
  cfg = dataclasses.replace(ModelConfig.from_config(model_config("nano")), vocab_size=vocab_size, **overrides)
  table = ta.vocab_table(small_vocab(vocab_size))
  scene = dummy_scene(np.random.default_rng(seed), max_agents=num_agents, max_map_tokens=num_map,
                      num_real_agents=num_real_agents)
  tokens = jax.jit(ta.tokenize_scene)(scene, table)
  mt = tm.map_tokens(scene, table.map_templates)
  agents = pol.agent_inputs(tokens, table, jnp.asarray(scene.agent_shape))
  model = pol.SmartPolicy(cfg)
  params = pol.fast_init(model, seed, mt, agents)
  return TinySetup(cfg, model, params, table, scene, tokens, mt, agents)
