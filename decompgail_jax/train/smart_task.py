"""The BC task of the SMART policy: cached scenes -> tokens -> teacher-forced logits and BC targets.

Per scene (vmapped over the batch): tokenize the logged agents with the motion vocabulary, encode
the map tokens, run the policy teacher-forced over the 18 token steps, and build the recovery
targets (smart_catk.md 7.1: the token from input pose k to the raw log at k+1, positions 1..16).
The loss mask is valid input ∧ valid target ∧ real agent ∧ real scene, and in training also the
CAT-K train mask (smart_catk.md 3): role agents, or agents within 100 m of the AV at the current
step with >= 5 valid future steps, at most `train_max_agents` of them (role agents first, the rest
by a random priority from the step key); positions beyond 150 m of the AV count as invalid.
"""
from __future__ import annotations

import itertools
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from decompgail_jax.data import scene as scene_lib
from decompgail_jax.errors import UserError
from decompgail_jax.models.layers import numpy_init
from decompgail_jax.train.task import BCTask, DataSpec, TokenPredictions


def load_vocabulary(tokens_cfg: ml_collections.ConfigDict):
  """`tokens.vocab_path`, or (when empty) the small synthetic vocabulary built from the config."""
  from decompgail_jax.tokens import vocab as vocab_lib
  if tokens_cfg.vocab_path:
    return vocab_lib.load_vocab(tokens_cfg.vocab_path)
  return vocab_lib.synthetic_vocab(tokens_cfg)


def train_mask(scene: scene_lib.Scene, key: jax.Array, max_agents: int) -> tuple[jax.Array, jax.Array]:
  """CAT-K's training transform for one scene: (valid bool [A, T] within 150 m of the AV, train bool [A])."""
  cur = scene_lib.CURRENT_INDEX
  valid = scene.agent_valid & scene.agent_mask[:, None]
  is_av = scene.agent_role[:, 0] & scene.agent_mask
  av = jnp.argmax(is_av)
  d = jnp.linalg.norm(scene.agent_xyz - scene.agent_xyz[av][None], axis=-1)  # [A, T]
  valid = valid & ((d < 150.0) | ~jnp.any(is_av))
  role = jnp.any(scene.agent_role, axis=-1) & scene.agent_mask
  near = (d[:, cur] < 100.0) & (jnp.sum(valid[:, cur + 1:], axis=-1) >= 5)
  cand = (role | near) & scene.agent_mask
  priority = jnp.where(role, 2.0, jax.random.uniform(key, role.shape)) + jnp.where(cand, 0.0, -10.0)
  rank = jnp.argsort(jnp.argsort(-priority))
  return valid, cand & (rank < max_agents)


DROPOUT_PRNGS = ("rbg", "threefry")


def dropout_key(key: jax.Array, impl: str = "rbg") -> jax.Array:
  """The dropout key of a training step from its (Threefry) key.

  impl "rbg" (`train.dropout_prng`, the default): a key of JAX's "rbg" implementation drawn from
  `key`, whose random bits are one XLA RngBitGenerator op per mask instead of an inlined Threefry
  hash: `bin/benchmark train_step --presets tiny --agents 50 --steps 3 --dropout-prng threefry,rbg`
  compiled the step in 33.0 s vs 42.9 s, at the same step time (4.35 vs 4.27 s). Deterministic given `key` and identical across shardings; a scene's masks may depend on
  the batch it is in (rbg's vmap over keys is not per key), which dropout does not mind.
  "threefry": `key` itself."""
  if check_dropout_prng(impl) == "threefry":
    return key
  return jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")


def check_dropout_prng(impl: str) -> str:
  """`impl`, or a one-line config error when it is not one of DROPOUT_PRNGS."""
  if impl not in DROPOUT_PRNGS:
    raise UserError(f"config: train.dropout_prng={impl!r} is not one of {DROPOUT_PRNGS}")
  return impl


def make_task(config: ml_collections.ConfigDict, spec: DataSpec) -> BCTask:
  """The SMART BC task over `config.train.train_cache` / `config.train.eval_cache` (cache folders)."""
  from decompgail_jax.models.policy import SmartPolicy, agent_inputs
  from decompgail_jax.models.policy import init_params as policy_init
  from decompgail_jax.models.presets import ModelConfig
  from decompgail_jax.sim import rollout as rollout_lib
  from decompgail_jax.sim.config import RolloutConfig
  from decompgail_jax.tokens import agent as agent_tok
  from decompgail_jax.tokens import map as map_tok

  vocab = load_vocabulary(config.tokens)
  mcfg = ModelConfig.from_config(config.model)
  if mcfg.vocab_size != vocab.size:
    raise UserError(f"config: model.vocab_size={mcfg.vocab_size} but the vocabulary has {vocab.size} tokens "
                    f"(tokens.vocab_path={config.tokens.vocab_path!r})")
  model = SmartPolicy(mcfg)
  table = agent_tok.vocab_table(vocab)
  heading_threshold = float(config.tokens.heading_threshold)
  tcfg = config.train
  max_train_agents = int(tcfg.get("train_max_agents", 32))
  dropout_prng = check_dropout_prng(str(tcfg.get("dropout_prng", "rbg")))  # here, not inside the first step
  noise_k, noise_temp = int(tcfg.get("token_noise_k", 1)), float(tcfg.get("token_noise_temperature", 0.2))
  if noise_k < 1 or noise_k > vocab.size or not noise_temp > 0:
    raise UserError(f"config: train.token_noise_k={noise_k} must be in 1..{vocab.size} and "
                    f"train.token_noise_temperature={noise_temp} > 0")
  closed_k = int(tcfg.get("closed_loop_k", 0))
  if closed_k < 0 or closed_k > vocab.size or (closed_k and noise_k > 1):
    raise UserError(f"config: train.closed_loop_k={closed_k} must be in 0..{vocab.size}, and 0 with "
                    f"train.token_noise_k={noise_k} > 1 (one training chain at a time)")
  # CAT-K's closed-loop SFT chain: the current policy's rollout, each decision the top-k token nearest the log.
  closed_cfg = RolloutConfig(num_rollouts=1, top_k=max(closed_k, 1), distribution="closest_top_k",
                             heading_threshold=heading_threshold)

  def closed_loop_chain(params, scene, key):
    """(pos [A, 18, 2], heading [A, 18], valid [A, 18], idx [A, 18]) of one closest-among-top-k rollout
    (no gradient flows into it: the loss is the teacher-forced one over this chain)."""
    ro = rollout_lib.rollout(jax.lax.stop_gradient(params), model, scene, key, closed_cfg, table)
    return ro.pos[0], ro.heading[0], ro.valid[0], ro.idx[0]

  def scene_inputs(scene, noise=None):
    tokens = agent_tok.tokenize_scene(scene, table, heading_threshold, noise=noise)
    return tokens, map_tok.map_tokens(scene, table.map_templates), agent_inputs(tokens, table, scene.agent_shape)

  def init_params(key: jax.Array) -> Any:
    scene = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), scene_lib.abstract_scene(config.data))
    return policy_init(model, table, key, scene, heading_threshold)

  def predict_scene(params, scene, scene_ok, key):
    train = key is not None
    noise = None
    if train:
      mask_key, drop_key = jax.random.split(key)
      valid, trained = train_mask(scene, mask_key, max_train_agents)
      scene = scene.replace(agent_valid=valid)
      if noise_k > 1:  # fold_in, not a third split: runs without noise keep their exact keys
        noise = agent_tok.TokenNoise(jax.random.fold_in(key, 3), noise_k, noise_temp)
    tokens, mt, inp = scene_inputs(scene, noise)
    pos, heading, valid = tokens.pos, tokens.heading, tokens.valid
    if train and closed_k:
      pos, heading, valid, idx = closed_loop_chain(params, scene, jax.random.fold_in(key, 4))
      inp = agent_inputs(tokens, table, scene.agent_shape, pos=pos, heading=heading, valid=valid, idx=idx)
    out = model.apply({"params": params}, mt, inp, deterministic=not train,
                      rngs={"dropout": dropout_key(drop_key, dropout_prng)} if train else {})
    target, mask = agent_tok.recovery_targets(table, tokens.agent_type, pos, heading, valid,
                                              tokens.gt_pos_raw, tokens.gt_head_raw, tokens.gt_valid_raw)
    mask = mask & scene.agent_mask[:, None] & scene_ok
    if train:
      mask = mask & trained[:, None]
    return TokenPredictions(logits=out.logits, targets=target, mask=mask)

  def predict(params, batch, key):
    scenes, ok = batch.scene, batch.mask
    b = ok.shape[0]
    if key is None:
      return jax.vmap(lambda s, m: predict_scene(params, s, m, None))(scenes, ok)
    return jax.vmap(lambda s, m, k: predict_scene(params, s, m, k))(scenes, ok, jax.random.split(key, b))

  def loader(cache: str, train: bool, start: int = 0):
    from decompgail_jax.data.loader import SceneLoader
    if not cache:
      raise UserError(f"config: train.{'train_cache' if train else 'eval_cache'} is empty (a bin/preprocess cache folder)")
    lcfg = config.data.loader
    return SceneLoader(cache, spec.host_batch * spec.process_count, seed=int(tcfg.seed), train=train,
                       device_put=False, start_batch=start, read_threads=lcfg.read_threads,
                       read_buffer=lcfg.read_buffer, device_prefetch=lcfg.device_prefetch,
                       worker_count=lcfg.worker_count)

  def train_batches(start: int):
    return iter(loader(tcfg.train_cache, True, start))

  eval_batches = None
  if tcfg.get("eval_cache"):
    limit = int(tcfg.get("eval_max_batches", 0))

    def eval_batches():
      it = iter(loader(tcfg.eval_cache, False))
      return itertools.islice(it, limit) if limit > 0 else it

  return BCTask(init_params=init_params, host_init=numpy_init, predict=predict, train_batches=train_batches, eval_batches=eval_batches,
                vocab_hash=vocab.content_hash, extras={"model": model, "vocab": vocab, "table": table})
