"""Agent motion tokens in JAX: tokenize logs, detokenize tokens to 10 Hz poses, BC recovery targets.

Token k (k = 0..17) covers 10 Hz steps 5k -> 5k+5 and ends at the pose of step 5(k+1)
(smart_catk.md 0.1). Matching places every token of the agent's type at the current *tokenized*
pose and picks the one whose final canonical box is closest (mean corner distance) to the target
box (5.3); an invalid token re-anchors the chain on the raw pose. All functions are pure and
jit-able (callers jit); per-agent code is `vmap`ped and time runs in `lax.scan`.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.tokens.vocab import Vocab

SHIFT = 5
NUM_TOKEN_STEPS = 18
DT = 0.1


@flax.struct.dataclass
class VocabTable:
  """The vocabulary as device arrays.

  traj: f32 [3, V, 6, 3]      (x, y, heading) of each token's 6 poses, frame of pose 0.
  boxes: f32 [3, V, 6, 4, 2]  canonical boxes at those poses.
  box_size: f32 [3, 2]        canonical (length, width) per type.
  map_templates: f32 [N, 11, 2] SMART's map-token templates (`model.map_tokens = "templates"`), or None.
  """
  traj: jnp.ndarray
  boxes: jnp.ndarray
  box_size: jnp.ndarray
  map_templates: jnp.ndarray | None = None

  @property
  def end_box(self) -> jnp.ndarray:
    """f32 [3, V, 4, 2]: the final box of every token (the matching and embedding feature)."""
    return self.boxes[:, :, -1]


def vocab_table(vocab: Vocab) -> VocabTable:
  templates = vocab.map_templates
  return VocabTable(traj=jnp.asarray(vocab.traj), boxes=jnp.asarray(vocab.boxes),
                    box_size=jnp.asarray(vocab.box_size),
                    map_templates=None if templates is None else jnp.asarray(templates, jnp.float32))


@flax.struct.dataclass
class AgentTokens:
  """Tokenized agents, T = 18 token steps (token k ends at 10 Hz step 5(k+1)).

  idx: i32 [A, T]         matched token (0 where invalid).
  pos: f32 [A, T, 2]      tokenized end position (global frame; 0 where invalid).
  heading: f32 [A, T]     tokenized end heading (wrapped; 0 where invalid).
  valid: bool [A, T]      token valid: both ends valid after back-extrapolation.
  gt_pos_raw: f32 [A, T, 2], gt_head_raw: f32 [A, T], gt_valid_raw: bool [A, T]
                          raw (cleaned) log at steps 5, 10, ..., 90.
  corner_err: f32 [A, T]  mean corner distance between the matched and the logged end box.
  agent_type: i32 [A]
  """
  idx: jnp.ndarray
  pos: jnp.ndarray
  heading: jnp.ndarray
  valid: jnp.ndarray
  gt_pos_raw: jnp.ndarray
  gt_head_raw: jnp.ndarray
  gt_valid_raw: jnp.ndarray
  corner_err: jnp.ndarray
  agent_type: jnp.ndarray


# ------------------------------------------------------------------------------------------------
# Geometry.

def wrap_angle(a):
  """Wraps radians to [-pi, pi)."""
  return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def rotate(v, theta):
  """Rotates vectors v [..., 2] counter-clockwise by theta [...]."""
  c, s = jnp.cos(theta), jnp.sin(theta)
  return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def to_local(p, origin, heading):
  """Global points p [..., 2] into the frame (origin [..., 2], heading [...])."""
  return rotate(p - origin, -heading)


def to_global(p, origin, heading):
  return rotate(p, heading) + origin


def box_corners(pos, heading, size):
  """Corners [..., 4, 2] (front-left, front-right, rear-right, rear-left) of boxes.

  pos [..., 2], heading [...], size [..., 2] = (length, width).
  """
  sx = jnp.array([0.5, 0.5, -0.5, -0.5], jnp.float32)
  sy = jnp.array([0.5, -0.5, -0.5, 0.5], jnp.float32)
  local = jnp.stack([sx * size[..., :1], sy * size[..., 1:2]], -1)  # [..., 4, 2]
  return rotate(local, heading[..., None]) + pos[..., None, :]


def mean_corner_dist(a, b):
  """[...]: mean over the 4 corners of the Euclidean distance between boxes a, b [..., 4, 2]."""
  return jnp.sqrt(jnp.sum((a - b) ** 2, -1)).mean(-1)


# ------------------------------------------------------------------------------------------------
# Preprocessing (smart_catk.md 5.2).

def clean_heading(heading, valid, threshold: float = 1.5):
  """Copies the heading forward over jumps > threshold between consecutive valid steps.

  heading, valid: [T] (one agent; vmap for more). Sequential (`lax.scan`), so flips propagate.
  """
  def body(prev, x):
    h, v, pv = x
    jump = pv & v & (jnp.abs(wrap_angle(prev - h)) > threshold)
    h = jnp.where(jump, prev, h)
    return h, h

  pv = jnp.concatenate([jnp.zeros((1,), bool), valid[:-1]])
  _, rest = jax.lax.scan(body, heading[0], (heading[1:], valid[1:], pv[1:]))
  return jnp.concatenate([heading[:1], rest])


def extrapolate_back(xy, heading, valid, vel, shift: int = SHIFT, current: int = 10):
  """Constant-velocity back-extrapolation of a late-appearing agent to a token boundary.

  xy [T, 2], heading [T], valid [T], vel [T, 2] (one agent). With t0 its first valid step, the
  n = t0 mod shift steps before t0 (n = shift when t0 == current) become valid with heading h_t0
  and position p_t0 - (t0 - s) * 0.1 * v_t0. Returns (xy, heading, valid).
  """
  T = xy.shape[0]
  s = jnp.arange(T)
  any_valid = valid.any()
  t0 = jnp.argmax(valid)
  n = jnp.where(t0 == current, shift, t0 % shift)
  fill = any_valid & (s < t0) & (s >= t0 - n)
  back = (t0 - s).astype(jnp.float32)[:, None] * DT * vel[t0]
  xy = jnp.where(fill[:, None], xy[t0] - back, xy)
  heading = jnp.where(fill, heading[t0], heading)
  return xy, heading, valid | fill


# ------------------------------------------------------------------------------------------------
# Matching.

def match_token(end_box, size, pos, heading, tgt_pos, tgt_head):
  """Best token from pose (pos, heading) to the target pose (one agent).

  end_box [V, 4, 2] the type's final boxes, size [2] its canonical box; pos [2], heading [],
  tgt_pos [2], tgt_head []. Distances are in the start pose's frame (rigid, so equal to placing
  the tokens). Returns (idx i32 [], mean corner distance f32 []).
  """
  rel = to_local(tgt_pos, pos, heading)
  tgt_box = box_corners(rel, wrap_angle(tgt_head - heading), size)
  d = mean_corner_dist(end_box, tgt_box[None])
  idx = jnp.argmin(d)
  return idx.astype(jnp.int32), d[idx]


def token_poses(table: VocabTable, agent_type, idx, pos, heading):
  """The 6 global poses of tokens placed at (pos, heading).

  agent_type, idx: i32 [...] (same shape), pos [..., 2], heading [...].
  Returns (pos f32 [..., 6, 2], heading f32 [..., 6]); pose 0 is the start pose.
  """
  local = table.traj[agent_type, idx]  # [..., 6, 3]
  p = to_global(local[..., :2], pos[..., None, :], heading[..., None])
  h = wrap_angle(heading[..., None] + local[..., 2])
  return p, h


def apply_token(table: VocabTable, agent_type, idx, pos, heading):
  """End pose (pos [..., 2], heading [...]) of tokens placed at (pos, heading)."""
  p, h = token_poses(table, agent_type, idx, pos, heading)
  return p[..., -1, :], h[..., -1]


def detokenize(table: VocabTable, agent_type, idx, pos, heading):
  """The 5 poses at 10 Hz after the start pose: (pos [..., 5, 2], heading [..., 5])."""
  p, h = token_poses(table, agent_type, idx, pos, heading)
  return p[..., 1:, :], h[..., 1:]


def detokenize_sequence(table: VocabTable, agent_type, idx, pos0, head0):
  """10 Hz trajectory of token sequences from a start pose.

  agent_type [A], idx [A, K], pos0 [A, 2], head0 [A]. Returns (pos [A, 5K, 2], heading [A, 5K]).
  """
  def body(carry, k_idx):
    p, h = carry
    pp, hh = detokenize(table, agent_type, k_idx, p, h)
    return (pp[:, -1], hh[:, -1]), (pp, hh)

  _, (pp, hh) = jax.lax.scan(body, (pos0, head0), idx.T)  # [K, A, 5, ...]
  A, K = idx.shape
  return pp.transpose(1, 0, 2, 3).reshape(A, 5 * K, 2), hh.transpose(1, 0, 2).reshape(A, 5 * K)


def token_box_features(table: VocabTable, agent_type, idx):
  """The model's token feature: the final box flattened, f32 [..., 8] (agent_type, idx same shape)."""
  b = table.end_box[agent_type, idx]
  return b.reshape(b.shape[:-2] + (8,))


# ------------------------------------------------------------------------------------------------
# Tokenization.

@flax.struct.dataclass
class TokenNoise:
  """SMART's noisy tokenization (training only): each chain step samples among the `k` tokens whose
  final box is nearest the logged one, with logits -distance / `temperature` (metres), instead of
  taking the nearest. The chain then drifts off the log and the recovery targets (from the drifted
  pose back to the log) teach the policy to correct its own errors, which teacher forcing alone
  never shows it.

  key: the scene's PRNG key (agent a, step k use fold_in(fold_in(key, a), k)).
  k, temperature: static ints / floats (k = 1 is the plain argmin).
  """
  key: jax.Array
  k: int = flax.struct.field(pytree_node=False, default=1)
  temperature: float = flax.struct.field(pytree_node=False, default=1.0)


def _pick(d, noise_key, k: int, temperature: float):
  """The nearest token (noise_key None or k == 1), else a sample among the k nearest by -d / temperature."""
  if noise_key is None or k <= 1:
    return jnp.argmin(d).astype(jnp.int32)
  neg, cand = jax.lax.top_k(-d, k)
  j = jax.random.categorical(noise_key, neg / temperature)
  return cand[j].astype(jnp.int32)


def _tokenize_one(xy, head, valid, agent_type, table: VocabTable, num_steps: int, shift: int,
                  noise_key=None, noise_k: int = 1, noise_temperature: float = 1.0):
  end_box = table.end_box[agent_type]  # [V, 4, 2]
  end_pose = table.traj[agent_type, :, -1]  # [V, 3]
  size = table.box_size[agent_type]
  steps = shift * (jnp.arange(num_steps) + 1)
  tv = valid[steps - shift] & valid[steps]
  step_keys = None if noise_key is None else jax.vmap(lambda t: jax.random.fold_in(noise_key, t))(jnp.arange(num_steps))

  def body(carry, x):
    p, h = carry
    gp, gh, v, sk = x
    rel = to_local(gp, p, h)
    tgt = box_corners(rel, wrap_angle(gh - h), size)
    d = mean_corner_dist(end_box, tgt[None])
    i = _pick(d, sk, noise_k, noise_temperature)
    np_ = to_global(end_pose[i, :2], p, h)
    nh = wrap_angle(h + end_pose[i, 2])
    p2 = jnp.where(v, np_, gp)
    h2 = jnp.where(v, nh, gh)
    return (p2, h2), (jnp.where(v, i, 0), jnp.where(v, p2, 0.0), jnp.where(v, h2, 0.0), jnp.where(v, d[i], 0.0))

  _, (idx, pos, hd, err) = jax.lax.scan(body, (xy[0], head[0]), (xy[steps], head[steps], tv, step_keys))
  return idx, pos, hd, tv, err


def tokenize_agents(xy, heading, valid, vel, agent_type, table: VocabTable, heading_threshold: float = 1.5,
                    num_steps: int = NUM_TOKEN_STEPS, shift: int = SHIFT, current: int = 10,
                    noise: TokenNoise | None = None) -> AgentTokens:
  """Tokenizes logged agents: heading cleaning, back-extrapolation, then chain matching.

  xy [A, 91, 2], heading [A, 91], valid [A, 91] (False for padding), vel [A, 91, 2], agent_type [A].
  With `noise` the chain is SMART's noisy one (`TokenNoise`); `corner_err` is then the sampled
  token's distance.
  """
  xy = xy.astype(jnp.float32)
  heading = clean_heading_batch(heading.astype(jnp.float32), valid, heading_threshold)
  steps = shift * (jnp.arange(num_steps) + 1)
  gt_pos_raw, gt_head_raw, gt_valid_raw = xy[:, steps], wrap_angle(heading[:, steps]), valid[:, steps]
  xy_e, head_e, valid_e = jax.vmap(lambda a, b, c, d: extrapolate_back(a, b, c, d, shift, current))(
      xy, heading, valid, vel.astype(jnp.float32))
  if noise is None or noise.k <= 1:
    idx, pos, hd, tv, err = jax.vmap(lambda a, b, c, t: _tokenize_one(a, b, c, t, table, num_steps, shift))(
        xy_e, head_e, valid_e, agent_type)
  else:
    keys = jax.vmap(lambda a: jax.random.fold_in(noise.key, a))(jnp.arange(xy.shape[0]))
    idx, pos, hd, tv, err = jax.vmap(lambda a, b, c, t, k: _tokenize_one(
        a, b, c, t, table, num_steps, shift, k, noise.k, noise.temperature))(xy_e, head_e, valid_e, agent_type, keys)
  return AgentTokens(idx=idx, pos=pos, heading=hd, valid=tv, gt_pos_raw=gt_pos_raw, gt_head_raw=gt_head_raw,
                     gt_valid_raw=gt_valid_raw, corner_err=err, agent_type=agent_type.astype(jnp.int32))


def clean_heading_batch(heading, valid, threshold: float = 1.5):
  """`clean_heading` over agents: heading, valid [A, T]."""
  return jax.vmap(lambda h, v: clean_heading(h, v, threshold))(heading, valid)


def fill_gaps(xy, heading, vel, valid):
  """Linear interpolation over the invalid steps inside each track (smart_catk.md 2.1).

  xy [A, T, 2], heading [A, T], vel [A, T, 2], valid [A, T]. Between an agent's first and last valid
  step every gap is filled (heading along the shorter arc) and becomes valid; steps before the first
  or after the last valid one are untouched. So expert sequences have no mid-track holes, which
  rollouts never show. Returns (xy, heading, vel, valid).
  """
  T = valid.shape[-1]
  t = jnp.arange(T)
  prev = jax.lax.cummax(jnp.where(valid, t, -1), axis=valid.ndim - 1)
  nxt = jax.lax.cummin(jnp.where(valid, t, T), axis=valid.ndim - 1, reverse=True)
  inside = ~valid & (prev >= 0) & (nxt < T)
  pi, ni = jnp.clip(prev, 0, T - 1), jnp.clip(nxt, 0, T - 1)
  w = jnp.where(inside, (t - pi) / jnp.maximum(ni - pi, 1), 0.0).astype(jnp.float32)
  take = lambda a, i: jnp.take_along_axis(a, i.reshape(i.shape + (1,) * (a.ndim - i.ndim)), axis=1)
  lerp = lambda a: take(a, pi) + w.reshape(w.shape + (1,) * (a.ndim - w.ndim)) * (take(a, ni) - take(a, pi))
  fill = lambda a, b: jnp.where(inside.reshape(inside.shape + (1,) * (a.ndim - inside.ndim)), b, a)
  h0, h1 = take(heading, pi), take(heading, ni)
  return (fill(xy, lerp(xy)), fill(heading, wrap_angle(h0 + w * wrap_angle(h1 - h0))), fill(vel, lerp(vel)),
          valid | inside)


def tokenize_scene(scene, table: VocabTable, heading_threshold: float = 1.5,
                   noise: TokenNoise | None = None) -> AgentTokens:
  """`tokenize_agents` on a `Scene` (unbatched; vmap over scenes) after `fill_gaps`. Padding agents
  get no valid token; `noise` (training only) makes the chain SMART's noisy one."""
  valid = scene.agent_valid & scene.agent_mask[:, None]
  xy, heading, vel, valid = fill_gaps(scene.agent_xyz[..., :2].astype(jnp.float32),
                                      scene.agent_heading.astype(jnp.float32),
                                      scene.agent_vel.astype(jnp.float32), valid)
  return tokenize_agents(xy, heading, valid, vel, jnp.clip(scene.agent_type, 0, 2), table, heading_threshold,
                         noise=noise)


def recovery_targets(table: VocabTable, agent_type, pos, heading, valid, gt_pos_raw, gt_head_raw, gt_valid_raw,
                     first_position: int = 1):
  """BC / closed-loop targets (`use_gt_raw`): the token from the input pose k to the raw log at k+1.

  agent_type [A]; pos [A, T, 2], heading [A, T], valid [A, T]: the model's input poses (tokenized
  log or rollout); gt_*_raw [A, T, ...]. Aligned with the logits [A, T, V]: position k predicts
  token k+1. Returns (target i32 [A, T], mask bool [A, T]); mask = valid[k] & gt_valid_raw[k+1]
  & k >= first_position (CAT-K trains positions 1..16), and the last position is always masked.
  """
  T = pos.shape[1]
  end_box = table.end_box[agent_type]  # [A, V, 4, 2]
  size = table.box_size[agent_type]  # [A, 2]
  nxt_p = jnp.concatenate([gt_pos_raw[:, 1:], gt_pos_raw[:, -1:]], 1)
  nxt_h = jnp.concatenate([gt_head_raw[:, 1:], gt_head_raw[:, -1:]], 1)
  nxt_v = jnp.concatenate([gt_valid_raw[:, 1:], jnp.zeros_like(gt_valid_raw[:, :1])], 1)
  per_agent = jax.vmap(match_token)

  def one_step(x):
    p, h, tp, th = x
    return per_agent(end_box, size, p, h, tp, th)[0]

  target = jax.lax.map(one_step, (pos.transpose(1, 0, 2), heading.T, nxt_p.transpose(1, 0, 2), nxt_h.T)).T
  k = jnp.arange(T)
  mask = valid & nxt_v & (k >= first_position)[None]
  return jnp.where(mask, target, 0), mask


def vocab_table_from_np(traj: np.ndarray, box_size: np.ndarray) -> VocabTable:
  """A `VocabTable` straight from arrays (traj [3, V, 6, 3], box_size [3, 2])."""
  traj = jnp.asarray(traj, jnp.float32)
  size = jnp.asarray(box_size, jnp.float32)
  boxes = box_corners(traj[..., :2], traj[..., 2], size[:, None, None, :])
  return VocabTable(traj=traj, boxes=boxes, box_size=size)
