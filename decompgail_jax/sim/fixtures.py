"""Small, fast stand-ins for tests and benchmarks: a kinematic vocabulary table and a random-init policy.

`kinematic_table` draws V constant-speed / constant-yaw-rate snippets per type (token 0 = stand
still) without clustering, so any V is instant; the shapes match a real vocabulary's.
"""
from __future__ import annotations

import jax
import numpy as np

from decompgail_jax.models.policy import SmartPolicy, agent_inputs
from decompgail_jax.models.presets import ModelConfig, model_config
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok

BOX_SIZE = ((4.8, 2.0), (1.0, 1.0), (2.0, 1.0))  # canonical (length, width): vehicle, pedestrian, cyclist
MAX_SPEED = (20.0, 2.5, 8.0)


def kinematic_table(vocab_size: int, seed: int = 0) -> agent_tok.VocabTable:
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
  return agent_tok.vocab_table_from_np(traj, np.asarray(BOX_SIZE, np.float32))


def model_cfg(preset: str = "nano", **overrides) -> ModelConfig:
  """A preset's `ModelConfig` with field overrides (e.g. vocab_size=64, num_agent_layers=2)."""
  d = model_config(preset)
  for k, v in overrides.items():
    d[k] = v
  return ModelConfig.from_config(d)


def init_policy(mcfg: ModelConfig, table: agent_tok.VocabTable, scene, seed: int = 0):
  """(SmartPolicy, params) initialised on one unbatched `scene`."""
  model = SmartPolicy(mcfg)

  @jax.jit
  def init(key, scene, table):  # jitted: an eager Flax init dispatches (and compiles) every op
    tok = agent_tok.tokenize_scene(scene, table)
    return model.init({"params": key}, map_tok.map_tokens(scene), agent_inputs(tok, table, scene.agent_shape))["params"]

  return model, init(jax.random.key(seed), scene, table)
