"""Building blocks of the SMART backbone (smart_catk.md 6.1): MLPs, Fourier embedding, masked
softmax and the gated graph-attention layer over fixed-size neighbour sets.

Init follows the reference: Xavier-uniform weights and zero biases for linear layers, N(0, 0.02^2)
for embeddings and Fourier frequencies, LayerNorm (eps 1e-5) with unit scale and zero bias.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LN_EPS = 1e-5
xavier = nn.initializers.xavier_uniform()
emb_init = nn.initializers.normal(0.02)


def dense(features: int, use_bias: bool = True, name: str | None = None) -> nn.Dense:
  return nn.Dense(features, use_bias=use_bias, kernel_init=xavier, bias_init=nn.initializers.zeros, name=name)


def layer_norm(name: str | None = None) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=LN_EPS, name=name)


def masked_softmax(logits, mask, axis: int = -1):
  """Softmax over `axis` restricted to `mask`; a fully masked row gives all zeros (aggregates 0)."""
  neg = jnp.finfo(logits.dtype).min / 2
  x = jnp.where(mask, logits, neg)
  m = jnp.max(x, axis=axis, keepdims=True)
  e = jnp.exp(x - jax.lax.stop_gradient(m)) * mask
  s = jnp.sum(e, axis=axis, keepdims=True)
  return e / jnp.where(s > 0, s, 1.0)


class MLPLayer(nn.Module):
  """Linear -> LN -> ReLU -> Linear."""
  hidden: int
  out: int

  @nn.compact
  def __call__(self, x):
    return dense(self.out)(nn.relu(layer_norm()(dense(self.hidden)(x))))


class MLPEmbedding(nn.Module):
  """Linear(width) -> LN -> ReLU -> Linear(out) -> LN -> ReLU -> Linear(out) (width 128 as in CAT-K)."""
  out: int
  width: int = 128

  @nn.compact
  def __call__(self, x):
    x = nn.relu(layer_norm()(dense(self.width)(x)))
    x = nn.relu(layer_norm()(dense(self.out)(x)))
    return dense(self.out)(x)


def standardize(x):
  """LayerNorm without its affine part over the last axis: (x - mean) / sqrt(var + eps)."""
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) * jax.lax.rsqrt(var + LN_EPS)


@jax.custom_jvp
def sincos_turns(y):
  """(sin(2 pi y), cos(2 pi y)) for f32 y, by reduction to a quarter turn and Taylor polynomials.

  XLA's CPU sin / cos are scalar loops and dominate the Fourier edge embeddings (~13 ns per value);
  this is plain fused arithmetic (about 4x faster) and, working in turns, more accurate in float32
  than sin(2 pi y) (|error| < 1e-7 against float64, where float32 2 pi y alone loses 6e-6 at |y| ~ 10).
  """
  y = y - jnp.round(y)  # [-1/2, 1/2] turn
  z = 4.0 * y
  q = jnp.round(z)  # quadrant -2 .. 2
  r = (z - q) * (math.pi / 2)  # [-pi/4, pi/4]
  r2 = r * r
  s = r + r * r2 * (-1 / 6 + r2 * (1 / 120 + r2 * (-1 / 5040 + r2 * (1 / 362880))))
  c = 1.0 + r2 * (-0.5 + r2 * (1 / 24 + r2 * (-1 / 720 + r2 * (1 / 40320 - r2 / 3628800))))
  qi = q.astype(jnp.int32) & 3
  sin = jnp.where(qi == 0, s, jnp.where(qi == 1, c, jnp.where(qi == 2, -s, -c)))
  cos = jnp.where(qi == 0, c, jnp.where(qi == 1, -s, jnp.where(qi == 2, -c, s)))
  return sin, cos


@sincos_turns.defjvp
def _sincos_turns_jvp(primals, tangents):
  (y,), (dy,) = primals, tangents
  sin, cos = sincos_turns(y)
  w = (2.0 * math.pi) * dy
  return (sin, cos), (cos * w, -sin * w)


class FourierEmbedding(nn.Module):
  """Fourier features of D continuous inputs (separate weights per input) plus categorical embeddings.

  x [..., D] -> [..., H]. Per input i: phi_i = [cos(2 pi f_i x_i), sin(2 pi f_i x_i), x_i] (2F+1),
  e_i = Linear(H)(ReLU(LN(Linear(H)(phi_i)))); out = Linear(H)(ReLU(LN(sum_i e_i + sum categorical))).

  table: () evaluates every e_i at every row (exact). Otherwise one `TableAxis` per input: each
  e_i is a function of one scalar, so it is evaluated on that axis's grid (values and slopes, from
  the parameters, once per call) and read back by cubic Hermite interpolation. Per row this costs
  ~1k multiply-adds per input instead of (2F+1+H) x H: otherwise the relative-pose embeddings of
  the edges are most of the model's flops. The parameters are the same in both modes.
  """
  hidden: int
  num_inputs: int
  num_freq: int = 64
  table: tuple = ()

  @nn.compact
  def __call__(self, x, categorical: Sequence[jnp.ndarray] = ()):
    D, F, H = self.num_inputs, self.num_freq, self.hidden
    batched_xavier = nn.initializers.variance_scaling(1.0, "fan_avg", "uniform", in_axis=-2, out_axis=-1,
                                                      batch_axis=(0,))
    freqs = self.param("freqs", emb_init, (D, F))
    w1 = self.param("w1", batched_xavier, (D, 2 * F + 1, H))
    b1 = self.param("b1", nn.initializers.zeros, (D, H))
    g1 = self.param("ln_scale", nn.initializers.ones, (D, H))
    c1 = self.param("ln_bias", nn.initializers.zeros, (D, H))
    w2 = self.param("w2", batched_xavier, (D, H, H))
    b2 = self.param("b2", nn.initializers.zeros, (D, H))
    if self.table and len(self.table) != D:
      raise ValueError(f"FourierEmbedding: {len(self.table)} table axes for {D} inputs")

    def e_i(i, xi):  # one input's MLP on rows xi [N] -> [N, H], without its output bias
      sin, cos = sincos_turns(xi[:, None] * freqs[i])  # angle 2 pi f x: [N, F]
      # phi_i @ w1_i without materialising phi_i (a concatenation is a full extra pass)
      h = cos @ w1[i, :F] + sin @ w1[i, F:2 * F] + xi[:, None] * w1[i, 2 * F] + b1[i]
      return nn.relu(standardize(h) * g1[i] + c1[i]) @ w2[i]

    def e_group(ids, grid):  # the MLPs of inputs ids (G) on grids [G, n] -> [G, n, H], batched over G
      return jax.vmap(e_i)(jnp.asarray(ids), grid)

    lead = x.shape[:-1]
    xf = x.reshape(-1, D).astype(jnp.float32)
    e = b2.sum(0)
    if self.table:
      # inputs whose grids have the same size share one batched table build and one gather
      for n in sorted({a.n for a in self.table}):
        ids = tuple(i for i, a in enumerate(self.table) if a.n == n)
        e = e + hermite_lookup_group(tuple(self.table[i] for i in ids), functools.partial(e_group, ids),
                                     xf[:, list(ids)])
    else:
      # 2-D GEMMs over flattened rows, one per input (XLA's CPU batched einsum over D is slower).
      for i in range(D):
        e = e + e_i(i, xf[:, i])
    e = e.reshape(lead + (H,))
    for c in categorical:
      e = e + c
    return dense(H)(nn.relu(layer_norm()(e)))


@dataclasses.dataclass(frozen=True)
class TableAxis:
  """A uniform grid of `n` points on [lo, hi] for one scalar input; inputs outside are clamped.

  An integer-valued input on a grid through those integers is read back exactly (the Hermite
  weights are then exactly 1 and 0)."""
  lo: float
  hi: float
  n: int

  def __post_init__(self):
    if not (self.hi > self.lo and self.n >= 2):
      raise ValueError(f"TableAxis needs hi > lo and n >= 2, got {self}")


def rel_pose_table(points: int, max_dist: float, steps: int = 0) -> tuple:
  """The `FourierEmbedding.table` of a relative-pose embedding with `points` grid points per input:
  [distance in [0, max_dist], signed angle, heading difference] (+ the step difference -steps .. -1,
  exactly), or () for exact per-edge evaluation (points <= 0)."""
  if points <= 0:
    return ()
  axes = (TableAxis(0.0, max_dist, points), TableAxis(-math.pi, math.pi, points),
          TableAxis(-math.pi, math.pi, points))
  if steps:
    w = max(steps, 2)
    axes += (TableAxis(-float(w), -1.0, w),)
  return axes


def hermite_lookup(axis: TableAxis, fn, x):
  """fn: rows [N] -> [N, H], a (piecewise) smooth function of each scalar; returns fn(x) [N, H], interpolated.

  fn and its derivative are evaluated on the grid (one JVP) and packed per cell as
  [v_j, h m_j, v_j+1, h m_j+1], so each row costs one gather, combined with the cubic Hermite
  basis: the error is O(h^4) times the fourth derivative, and the first derivative is continuous,
  so gradients with respect to x stay smooth. Gradients with respect to fn's parameters flow
  through the grid evaluation. (`hermite_lookup_group` with one input.)"""
  return hermite_lookup_group((axis,), lambda grid: fn(grid[0])[None], x[:, None])


def hermite_lookup_group(axes: tuple, fn, x):
  """sum_g fn_g(x[:, g]) [N, H] for G inputs with grids of one size: `hermite_lookup` batched.

  axes: G `TableAxis` with the same n; fn: grids [G, n] -> [G, n, H] (input g's function on its
  grid); x [N, G]. One batched grid evaluation (and JVP) and one gather of [N, G, 4, H] cell rows
  instead of G of each; the same interpolation, summed over the G inputs."""
  n = axes[0].n
  if any(a.n != n for a in axes):
    raise ValueError(f"hermite_lookup_group: grids of different sizes {[a.n for a in axes]}")
  G = len(axes)
  lo = jnp.asarray([a.lo for a in axes], jnp.float32)
  step = jnp.asarray([(a.hi - a.lo) / (a.n - 1) for a in axes], jnp.float32)
  grid = lo[:, None] + step[:, None] * jnp.arange(n, dtype=jnp.float32)[None]  # [G, n]
  v, m = jax.jvp(fn, (grid,), (jnp.ones_like(grid),))  # [G, n, H]
  hm = step[:, None, None] * m
  cells = jnp.stack([v[:, :-1], hm[:, :-1], v[:, 1:], hm[:, 1:]], 2)  # [G, n-1, 4, H]
  u = jnp.clip((x - lo) / step, 0.0, n - 1.0)  # [N, G]
  j = jnp.minimum(jnp.floor(u), n - 2.0)
  t = u - j
  t2, s = t * t, 1.0 - t
  basis = jnp.stack([(1.0 + 2.0 * t) * s * s, t * s * s, t2 * (3.0 - 2.0 * t), t2 * (t - 1.0)], -1)  # [N, G, 4]
  rows = jnp.arange(G, dtype=jnp.int32) * (n - 1) + j.astype(jnp.int32)
  c = cells.reshape(G * (n - 1), 4, -1)[rows]  # [N, G, 4, H]
  return jnp.sum(basis[..., None] * c, (1, 2))


def gather_standardized(src, nbr):
  """Neighbour rows of a node table, standardized: src [N, H], nbr i32 [..., K] -> [..., K, H].

  Standardizing the N rows before the gather costs O(N H) instead of O(|nbr| H); every layer that
  attends over the same static sources (the map) can share one such gather."""
  return standardize(src)[nbr]


class _DenseParams(nn.Module):
  """The parameters of `dense(features)` (kernel [in, features], bias), for layers that use them unapplied."""
  features: int
  use_bias: bool = True

  @nn.compact
  def __call__(self, in_dim: int):
    kernel = self.param("kernel", xavier, (in_dim, self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,)) if self.use_bias else None
    return kernel, bias


class _LayerNormParams(nn.Module):
  """The parameters of `layer_norm()` (scale, bias [dim])."""

  @nn.compact
  def __call__(self, dim: int):
    return self.param("scale", nn.initializers.ones, (dim,)), self.param("bias", nn.initializers.zeros, (dim,))


def edge_pair(src_hat, r_hat):
  """[src_hat | r_hat] on the last axis: [..., K, H], [..., K, R] -> [..., K, H + R], the form
  `GraphAttention` reads edges in. Build it once where several layers attend over the same edges."""
  return jnp.concatenate([src_hat, r_hat], -1)


ATTENTION_FORMS = ("associative", "per_edge")  # `ModelConfig.attention`: the first is the default


def check_attention(form) -> None:
  """A one-line ValueError unless `form` is one of ATTENTION_FORMS."""
  if form not in ATTENTION_FORMS:
    raise ValueError(f"model.attention={form!r}: choose from {', '.join(ATTENTION_FORMS)}")


class GraphAttention(nn.Module):
  """QCNet-style gated graph attention over fixed-size neighbour sets (smart_catk.md 6.1).

  x_dst [..., H]: targets. src_hat [..., K, H]: each target's K source nodes, standardized
  (`gather_standardized`; for self-attention the targets' own table). r_hat [..., K, R]: the edge
  embeddings, standardized; or r_hat=None and src_hat = `edge_pair(src_hat, r_hat)` [..., K, H + R]
  (then H = `hidden`). mask bool [..., K]. Self-attention shares one pre-LN for targets and sources;
  bipartite uses two.

  The math is the reference's: q = W_q LN(x_dst), k_j = W_k LN(x_j) + W_kr LN(r_j),
  v_j = W_v LN(x_j) + W_vr LN(r_j), softmax over neighbours, gated update, FFN. By default it is
  evaluated associatively: LN(.) = g * hat + b is linear in hat, so q . k_j = (g_s W_k^T q) . x_hat_j +
  (g_r W_kr^T q) . r_hat_j + (a term constant over j, which the softmax cancels), and
  sum_j a_j v_j = W_v (g_s sum_j a_j x_hat_j + b_s sum_j a_j) + (the same for r) + biases.
  Keys and values are never formed per edge: per layer each edge costs 4 x heads x H multiply-adds
  instead of 4 x H^2, and the standardized edge tensors are shared by all layers. Sources and edge
  embeddings are read as one [..., K, H + R] tensor: two per-edge contractions of width H + R run
  faster on XLA's CPU than four of width H (they are thin: `heads` columns).

  attention: "associative" (the above) or "per_edge": keys and values formed per edge, as one
  [..., K, H + R] x [H + R, 2 x heads x d] product (the wide matmuls an accelerator's matrix units
  run well). Same parameters, same results up to float rounding (`ModelConfig.attention` sets it
  for every layer of the policy).
  """
  hidden: int
  num_heads: int
  head_dim: int
  dropout: float = 0.1
  bipartite: bool = False
  attention: str = ATTENTION_FORMS[0]

  @nn.compact
  def __call__(self, x_dst, src_hat, r_hat, mask, deterministic: bool = True):
    nh, d = self.num_heads, self.head_dim
    nd = nh * d
    H = self.hidden if r_hat is None else src_hat.shape[-1]  # the sources' width
    e = src_hat if r_hat is None else edge_pair(src_hat, r_hat)
    R = e.shape[-1] - H
    g_d, b_d = _LayerNormParams(name="ln_dst")(x_dst.shape[-1])
    g_s, b_s = _LayerNormParams(name="ln_src")(H) if self.bipartite else (g_d, b_d)
    g_r, b_r = _LayerNormParams(name="ln_r")(R)
    w_k, _ = _DenseParams(nd, use_bias=False, name="k")(H)
    w_v, b_v = _DenseParams(nd, name="v")(H)
    w_kr, _ = _DenseParams(nd, use_bias=False, name="k_r")(R)
    w_vr, b_vr = _DenseParams(nd, name="v_r")(R)
    xd = standardize(x_dst) * g_d + b_d
    q = dense(nd, name="q")(xd).reshape(xd.shape[:-1] + (nh, d)) / math.sqrt(d)
    drop = lambda a: nn.Dropout(self.dropout)(a, deterministic=deterministic)
    check_attention(self.attention)
    if self.attention == "per_edge":
      ln = e * jnp.concatenate([g_s, g_r]) + jnp.concatenate([b_s, b_r])  # the pre-LN of every edge's inputs
      kv = ln @ jnp.concatenate([jnp.concatenate([w_k, w_kr]), jnp.concatenate([w_v, w_vr])], 1)  # [..., K, 2 nd]
      k = kv[..., :nd].reshape(kv.shape[:-1] + (nh, d))
      v = (kv[..., nd:] + b_v + b_vr).reshape(kv.shape[:-1] + (nh, d))
      alpha = drop(masked_softmax(jnp.einsum("...hd,...khd->...kh", q, k), mask[..., None], axis=-2))
      agg = jnp.einsum("...kh,...khd->...hd", alpha, v)
    else:
      # the source and edge LayerNorm scales folded into the stacked key / value weights [H + R, nh, d]
      g = jnp.concatenate([g_s, g_r])[:, None, None]
      w_kc = jnp.concatenate([w_k, w_kr]).reshape(H + R, nh, d) * g
      w_vc = jnp.concatenate([w_v, w_vr]).reshape(H + R, nh, d) * g
      b_c = (b_s @ w_v + b_r @ w_vr + b_v + b_vr).reshape(nh, d)  # what a unit of attention mass adds
      qk = jnp.einsum("...hd,ihd->...hi", q, w_kc)  # [..., nh, H + R]
      scores = jnp.einsum("...ki,...hi->...kh", e, qk)
      alpha = drop(masked_softmax(scores, mask[..., None], axis=-2))
      tot = alpha.sum(-2)[..., None]  # [..., nh, 1]: 1, or 0 for a target without neighbours
      rho = jnp.einsum("...kh,...ki->...hi", alpha, e)  # [..., nh, H + R]
      agg = jnp.einsum("...hi,ihd->...hd", rho, w_vc) + tot * b_c
    agg = agg.reshape(xd.shape[:-1] + (nd,))
    gate = nn.sigmoid(dense(nd, name="gate")(jnp.concatenate([agg, xd], -1)))
    upd = agg + gate * (dense(nd, name="self")(xd) - agg)
    x = x_dst + layer_norm("ln_post")(dense(self.hidden, name="out")(upd))
    h = dense(4 * self.hidden, name="ff1")(layer_norm("ln_ff_pre")(x))
    h = nn.Dropout(self.dropout)(nn.relu(h), deterministic=deterministic)
    return x + layer_norm("ln_ff_post")(dense(self.hidden, name="ff2")(h))


def reference_init(path: tuple[str, ...], shape, rng) -> "np.ndarray":
  """The reference init of one parameter by its role (smart_catk.md 6.1): Xavier-uniform kernels,
  N(0, 0.02^2) embeddings and Fourier frequencies, unit LayerNorm scales, zero biases."""
  import numpy as np
  name = path[-1]
  if name in ("bias", "b1", "b2", "ln_bias"):
    return np.zeros(shape, np.float32)
  if name in ("scale", "ln_scale"):
    return np.ones(shape, np.float32)
  if name in ("embedding", "freqs"):
    return rng.normal(0.0, 0.02, shape).astype(np.float32)
  if name in ("kernel", "w1", "w2"):
    lim = np.sqrt(6.0 / (shape[-2] + shape[-1]))
    return rng.uniform(-lim, lim, shape).astype(np.float32)
  raise ValueError(f"no init rule for parameter {'/'.join(path)}")


def numpy_init(shapes, seed: int) -> dict:
  """A parameter tree with the structure of `shapes` (e.g. `jax.eval_shape(module.init, ...)`), drawn
  with numpy from `seed` by `reference_init`: deterministic, and ready in about a second on CPU where
  a jitted `init` compiles random-number kernels for tens of seconds."""
  import flax
  import flax.traverse_util
  import numpy as np
  flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(shapes))
  rng = np.random.default_rng(seed)
  return flax.traverse_util.unflatten_dict({k: jnp.asarray(reference_init(k, v.shape, rng))
                                            for k, v in sorted(flat.items())})
