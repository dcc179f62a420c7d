"""The closed-loop rollout engine: R rollouts of 16 token decisions per scene, vmapped over scenes.

  out = rollout(params, model, scenes, key, cfg, table)        # pure; jit it (cfg, model static)
  run = make_rollout_fn(model, cfg, mesh)                       # jitted over a ('data',) mesh
  out = run(params, scenes, scene_keys(key, scenes.scenario_index), table)

Per scene (smart_catk.md 8): tokenize the log, encode the map ONCE, run the decoder teacher-forced
over the 2 history tokens ONCE (its last-step logits are the first decision, its per-layer
features fill the `DecoderCache`), then per rollout (vmap over R) a `lax.scan` over the 16
decisions: sample a token, place its 6 boxes at the current pose (5.4), the new pose is box 5 and
the 10 Hz poses are boxes 1..5, feed the token to `SmartPolicy.step` (per-layer caches of the last W
tokens) for the next logits. z is held at the current step's logged z.

Agents: the simulated ones are the real agents valid at the current step (10). Others are invisible
to the model (valid False at every token), never move (poses hold their step-10 log pose, zeros for
padding) and get token 0, log-prob 0, value 0. A simulated agent whose history token 1 is invalid
starts from its raw step-10 pose (after gap filling and back-extrapolation this no longer happens).

Log replay (`cfg.teacher_forced`, `log_replay`): the decisions are the tokenized log's tokens. The
tokenizer fills gaps inside a track (`agent_tok.fill_gaps`) and extrapolates late starts back to
step 5, so a simulated agent's log token is invalid only once its track has ended (the agent left
or is no longer observed). There it is invalid for the model, and its 10 Hz output is the raw log
as stored (`scene.agent_xyz`, steps 11..90): the log where valid, WOMD's stored values (0, 0) where
not, exactly as the WOSAC tools' log replay submits it. WOSAC scores every simulated step as valid,
so an agent held where it was last seen would stand in the way of the agents behind it; following
the stored log it leaves the scene as it does in the log. Its token-rate pose (the chain, which
the model would read) re-anchors on the raw log pose only where that pose is valid, else holds:
never on the stored (0, 0). Where log tokens are valid, token indices and token-rate poses
reproduce `tokenize_scene`. These poses depend on no params: `tokenized_log` gives
them (the "tokenized log" baseline, the vocabulary's ceiling) without a model.

Keys: scene s uses keys[s] (or fold_in(key, s) for a scalar key), rollout r fold_in(scene key, r),
decision t fold_in(rollout key, t), agent a fold_in(decision key, a): a scene's rollouts depend
on nothing but its own key, so they do not depend on the batch, its sharding or the padding.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from decompgail_jax import xla_options
from decompgail_jax.data.scene import CURRENT_INDEX, NUM_FUTURE, Scene
from decompgail_jax.models.policy import SmartPolicy, agent_inputs, cache_from_output, step_inputs
from decompgail_jax.sim import sampling
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok

NUM_HISTORY_TOKENS = 2
NUM_DECISIONS = agent_tok.NUM_TOKEN_STEPS - NUM_HISTORY_TOKENS  # 16
SHIFT = agent_tok.SHIFT


@flax.struct.dataclass
class RolloutOutput:
  """Rollouts of a scene batch: S scenes, R rollouts, A agents, 18 tokens (0-1 history), 16 decisions.

  idx: i32 [S, R, A, 18]          tokens (0-1 from the tokenized log; 0 where not simulated).
  pos: f32 [S, R, A, 18, 2]       token-rate end poses (global frame); heading: f32 [S, R, A, 18].
  valid: bool [S, R, A, 18]       the validity the model was fed at each token (history: the
                                  tokenized log's; decisions: simulated agent, and in log replay
                                  also a valid log token). A teacher-forced `SmartPolicy.forward`
                                  over (pos, heading, valid, idx) recomputes every decision.
  x, y, z, heading_10hz: f32 [S, R, A, 80]   10 Hz poses of steps 11..90; z = step-10 logged z.
  log_prob: f32 [S, R, A, 16]     log pi(token t+2) under cfg's distribution (0 where not valid).
  value: f32 [S, R, A, 16]        value head at the state of decision t (0 where not valid).
  agent_valid: bool [S, A]        simulated agents (real and valid at the current step).
  logits: f32 [S, R, A, 16, V] or None (cfg.return_logits): the distribution of each decision.
  """
  idx: jnp.ndarray
  pos: jnp.ndarray
  heading: jnp.ndarray
  valid: jnp.ndarray
  x: jnp.ndarray
  y: jnp.ndarray
  z: jnp.ndarray
  heading_10hz: jnp.ndarray
  log_prob: jnp.ndarray
  value: jnp.ndarray
  agent_valid: jnp.ndarray
  logits: jnp.ndarray | None = None


@flax.struct.dataclass
class LogReplay:
  """The log-replay decisions of one scene (no S or R axis): A agents, 16 decisions (tokens 2..17).

  idx: i32 [A, 16]              the tokenized log's tokens (0 where not `valid`).
  valid: bool [A, 16]           simulated agent and valid log token (what the model is fed).
  pos: f32 [A, 16, 2], heading: f32 [A, 16]        token-rate end poses (steps 15, 20, ..., 90).
  sub_pos: f32 [A, 16, 5, 2], sub_heading: f32 [A, 16, 5]   10 Hz poses of steps 5k+1..5k+5.
  """
  idx: jnp.ndarray
  valid: jnp.ndarray
  pos: jnp.ndarray
  heading: jnp.ndarray
  sub_pos: jnp.ndarray
  sub_heading: jnp.ndarray


def simulated_agents(scene: Scene):
  """bool [A]: the agents a rollout simulates (real and valid at the current step)."""
  return scene.agent_mask & scene.agent_valid[:, CURRENT_INDEX]


def start_pose(scene: Scene, tokens: agent_tok.AgentTokens, sim):
  """(pos f32 [A, 2], heading f32 [A]) at step 10: the tokenized pose, else (token 1 invalid) the raw
  one for simulated agents and the logged one for the others (they never move)."""
  log_xy = scene.agent_xyz[:, CURRENT_INDEX, :2].astype(jnp.float32)
  log_head = scene.agent_heading[:, CURRENT_INDEX].astype(jnp.float32)
  pos0 = jnp.where(tokens.valid[:, 1:2], tokens.pos[:, 1], jnp.where(sim[:, None], tokens.gt_pos_raw[:, 1], log_xy))
  head0 = jnp.where(tokens.valid[:, 1], tokens.heading[:, 1], jnp.where(sim, tokens.gt_head_raw[:, 1], log_head))
  return pos0, head0


def held_z(scene: Scene):
  """f32 [A]: the z every 10 Hz output holds (the current step's logged z; 0 for padding)."""
  return jnp.where(scene.agent_mask, scene.agent_xyz[:, CURRENT_INDEX, 2], 0.0).astype(jnp.float32)


def log_replay(table: agent_tok.VocabTable, scene: Scene, tokens: agent_tok.AgentTokens, sim, pos0, head0) -> LogReplay:
  """The 16 log-replay decisions of one scene from the start pose (pos0 [A, 2], head0 [A]); sim bool [A].

  A valid log token is placed at the current pose (the tokenizer's chain). An invalid one (the
  track has ended) outputs the raw 10 Hz log as stored, and its end re-anchors on the raw token-rate
  pose only where that is valid, else holds (module docstring). Agents not simulated hold their
  pose. Pure; depends on no params.
  """
  A = sim.shape[0]
  h = NUM_HISTORY_TOKENS
  atype = tokens.agent_type
  fut = slice(CURRENT_INDEX + 1, CURRENT_INDEX + 1 + NUM_FUTURE)
  raw_p = scene.agent_xyz[:, fut, :2].astype(jnp.float32).reshape(A, NUM_DECISIONS, SHIFT, 2)
  raw_h = agent_tok.wrap_angle(scene.agent_heading[:, fut].astype(jnp.float32)).reshape(A, NUM_DECISIONS, SHIFT)
  per_t = lambda a: jnp.moveaxis(a[:, h:], 1, 0)  # [A, 18, ...] -> [16, A, ...]
  xs = (per_t(tokens.idx), per_t(tokens.valid), per_t(tokens.gt_pos_raw), per_t(tokens.gt_head_raw),
        per_t(tokens.gt_valid_raw), jnp.moveaxis(raw_p, 1, 0), jnp.moveaxis(raw_h, 1, 0))

  def body(carry, x):
    p, hd = carry
    idx, tok_ok, gp, gh, gv, rp, rh = x
    ok = sim & tok_ok
    idx = jnp.where(ok, idx, 0)
    p6, h6 = agent_tok.token_poses(table, atype, idx, p, hd)  # [A, 6, 2], [A, 6]
    anchor = sim & ~ok
    sub_p = jnp.where(ok[:, None, None], p6[:, 1:], jnp.where(anchor[:, None, None], rp, p[:, None]))
    sub_h = jnp.where(ok[:, None], h6[:, 1:], jnp.where(anchor[:, None], rh, hd[:, None]))
    # The token end: the tokenizer's re-anchor where the raw pose is valid, else the chain holds.
    end_p = jnp.where(ok[:, None], p6[:, -1], jnp.where((anchor & gv)[:, None], gp, p))
    end_h = jnp.where(ok, h6[:, -1], jnp.where(anchor & gv, gh, hd))
    return (end_p, end_h), LogReplay(idx=idx, valid=ok, pos=end_p, heading=end_h, sub_pos=sub_p, sub_heading=sub_h)

  _, ys = jax.lax.scan(body, (pos0, head0), xs)
  return jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), ys)


def tokenized_log(scene: Scene, table: agent_tok.VocabTable, heading_threshold: float = 1.5):
  """The "tokenized log" baseline of one scene: the log-replay rollout's 10 Hz output, no model needed.

  Equal to `rollout(..., RolloutConfig(teacher_forced=True))`'s x, y, z, heading_10hz for every
  rollout (those poses depend on no params). Returns (x, y, z, heading) f32 [A, 80] (steps 11..90).
  """
  tokens = agent_tok.tokenize_scene(scene, table, heading_threshold)
  sim = simulated_agents(scene)
  pos0, head0 = start_pose(scene, tokens, sim)
  lr = log_replay(table, scene, tokens, sim, pos0, head0)
  A = sim.shape[0]
  p = lr.sub_pos.reshape(A, NUM_FUTURE, 2)
  z = jnp.broadcast_to(held_z(scene)[:, None], (A, NUM_FUTURE))
  return p[..., 0], p[..., 1], z, lr.sub_heading.reshape(A, NUM_FUTURE)


def _rollout_scene(params, model: SmartPolicy, table: agent_tok.VocabTable, scene: Scene, key, cfg: RolloutConfig):
  """One scene (no batch axis) -> RolloutOutput fields without the S axis."""
  variables = {"params": params}
  tokens = agent_tok.tokenize_scene(scene, table, cfg.heading_threshold)
  mf = model.apply(variables, map_tok.map_tokens(scene, table.map_templates), method=SmartPolicy.encode_map)
  atype = tokens.agent_type
  A = atype.shape[0]
  sim = simulated_agents(scene)

  # History (tokens 0-1), shared by every rollout.
  h = NUM_HISTORY_TOKENS
  hist_valid = tokens.valid[:, :h] & sim[:, None]
  hist = agent_inputs(tokens, table, scene.agent_shape, pos=tokens.pos[:, :h], heading=tokens.heading[:, :h],
                      valid=hist_valid, idx=tokens.idx[:, :h])
  hist_out = model.apply(variables, mf, hist, method=SmartPolicy.forward)
  cache0 = cache_from_output(model.cfg, hist_out, hist)
  pos0, head0 = start_pose(scene, tokens, sim)
  # Log replay: every decision and pose is known up front (the model only scores them).
  replay = log_replay(table, scene, tokens, sim, pos0, head0) if cfg.teacher_forced else None

  def decide(rkey, t, logits, pos, head):
    """Decision t (token t+2) from `logits` [A, V] at pose (pos, head): the chosen token and its poses."""
    if cfg.teacher_forced:
      at = lambda a: jax.lax.dynamic_index_in_dim(a, t, 1, keepdims=False)
      idx, ok = at(replay.idx), at(replay.valid)
      lp = sampling.log_prob(logits, idx, cfg)
      return (idx, ok, jnp.where(ok, lp, 0.0), at(replay.pos), at(replay.heading), at(replay.sub_pos),
              at(replay.sub_heading))
    if cfg.distribution == "closest_top_k":
      at = lambda a: jax.lax.dynamic_index_in_dim(a, t + h, 1, keepdims=False)  # the log at token t+2
      idx, lp = sampling.closest_among_top_k(logits, cfg.top_k, table, atype, pos, head, at(tokens.gt_pos_raw),
                                             at(tokens.gt_head_raw), at(tokens.gt_valid_raw))
    else:
      idx, lp = sampling.sample(logits, jax.random.fold_in(rkey, t), cfg)
    ok = sim
    idx = jnp.where(ok, idx, 0)
    p6, h6 = agent_tok.token_poses(table, atype, idx, pos, head)  # [A, 6, 2], [A, 6]
    new_p = jnp.where(ok[:, None], p6[:, -1], pos)
    new_h = jnp.where(ok, h6[:, -1], head)
    sub_p = jnp.where(ok[:, None, None], p6[:, 1:], pos[:, None])
    sub_h = jnp.where(ok[:, None], h6[:, 1:], head[:, None])
    return idx, ok, jnp.where(ok, lp, 0.0), new_p, new_h, sub_p, sub_h

  def one_rollout(rkey):
    def body(carry, t):
      cache, logits, value, pos, head = carry
      idx, ok, lp, new_p, new_h, sub_p, sub_h = decide(rkey, t, logits, pos, head)
      new = step_inputs(table, atype, idx, new_p, new_h, ok)
      out, cache = model.apply(variables, mf, cache, new, method=SmartPolicy.step)
      ys = (idx, ok, lp, jnp.where(ok, value, 0.0), new_p, new_h, sub_p, sub_h)
      if cfg.return_logits:
        ys = ys + (logits,)
      return (cache, out.logits, out.value, new_p, new_h), ys

    carry = (cache0, hist_out.logits[:, -1], hist_out.value[:, -1], pos0, head0)
    carry, ys = jax.lax.scan(body, carry, jnp.arange(NUM_DECISIONS - 1))
    _, logits, value, pos, head = carry
    last = decide(rkey, NUM_DECISIONS - 1, logits, pos, head)
    idx, ok, lp, new_p, new_h, sub_p, sub_h = last
    last = (idx, ok, lp, jnp.where(ok, value, 0.0), new_p, new_h, sub_p, sub_h)
    if cfg.return_logits:
      last = last + (logits,)
    # [15, A, ...] + [A, ...] -> [A, 16, ...]
    return jax.tree.map(lambda a, b: jnp.moveaxis(jnp.concatenate([a, b[None]], 0), 0, 1), ys, last)

  rkeys = jax.vmap(lambda r: jax.random.fold_in(key, r))(jnp.arange(cfg.num_rollouts))
  ys = jax.vmap(one_rollout)(rkeys)
  idx, ok, lp, value, tok_p, tok_h, sub_p, sub_h = ys[:8]
  R = cfg.num_rollouts
  rep = lambda a: jnp.broadcast_to(a[None], (R,) + a.shape)
  sub_p = sub_p.reshape(R, A, NUM_FUTURE, 2)
  z = held_z(scene)
  hist_pos = jnp.concatenate([tokens.pos[:, :1], pos0[:, None]], 1)
  hist_head = jnp.concatenate([tokens.heading[:, :1], head0[:, None]], 1)
  return RolloutOutput(
      idx=jnp.concatenate([rep(jnp.where(hist_valid, tokens.idx[:, :h], 0)), idx], 2),
      pos=jnp.concatenate([rep(hist_pos), tok_p], 2),
      heading=jnp.concatenate([rep(hist_head), tok_h], 2),
      valid=jnp.concatenate([rep(hist_valid), ok], 2),
      x=sub_p[..., 0], y=sub_p[..., 1], z=jnp.broadcast_to(z[None, :, None], (R, A, NUM_FUTURE)),
      heading_10hz=sub_h.reshape(R, A, NUM_FUTURE), log_prob=lp, value=value, agent_valid=sim,
      logits=ys[8] if cfg.return_logits else None)


def rollout(params, model: SmartPolicy, scenes: Scene, key, cfg: RolloutConfig,
            table: agent_tok.VocabTable) -> RolloutOutput:
  """Closed-loop rollouts of a scene batch (leading axis S on every Scene field) or of one scene.

  params: the policy params (replicated); model: the `SmartPolicy` module (static); key: one
  typed key (scene s uses fold_in(key, s)) or typed keys [S] (one per scene, e.g. `scene_keys`);
  cfg: static `RolloutConfig`; table: the `VocabTable` the model was trained with.
  Pure and jit-able; a single scene (no batch axis) gives outputs without the S axis.
  """
  single = scenes.agent_mask.ndim == 1
  if single:
    scenes = jax.tree.map(lambda a: a[None], scenes)
    key = key[None] if key.ndim == 0 else key
  S = scenes.agent_mask.shape[0]
  if key.ndim == 0:
    key = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.arange(S))
  out = jax.vmap(lambda sc, k: _rollout_scene(params, model, table, sc, k, cfg))(scenes, key)
  return jax.tree.map(lambda a: a[0], out) if single else out


def scene_keys(key, scenario_index):
  """Typed keys [S]: fold_in(key, scenario_index[s]), so a scene's rollouts depend only on its index."""
  return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(scenario_index).astype(jnp.uint32))


def make_rollout_fn(model: SmartPolicy, cfg: RolloutConfig, mesh: Mesh | None = None,
                    compiler_options: dict | None = None):
  """`rollout` jitted over a ('data',) mesh: run(params, scenes, keys [S], table) -> RolloutOutput.

  Scenes, keys and outputs are split along the scene axis (S must be a multiple of the mesh
  size); params and table are replicated. mesh=None: no sharding constraints (one device).
  compiler_options: passed to XLA; None: `xla_options.rollout_compiler_options()` (level 2 on CPU:
  faster compiles, same speed), {}: XLA's defaults (tests pass `xla_options.FAST_COMPILE`).
  """
  if compiler_options is None:
    compiler_options = xla_options.rollout_compiler_options()
  def rollout_program(params, scenes, keys, table):
    return rollout(params, model, scenes, keys, cfg, table)
  if mesh is None:
    return jax.jit(rollout_program, compiler_options=compiler_options)
  axis = mesh.axis_names[0]
  rep, batch = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec(axis))
  return jax.jit(rollout_program, in_shardings=(rep, batch, batch, rep), out_shardings=batch,
                 compiler_options=compiler_options)
