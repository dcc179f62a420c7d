"""Building blocks of the SMART backbone (smart_catk.md 6.1): MLPs, Fourier embedding, masked
softmax and the gated graph-attention layer over fixed-size neighbour sets.

Init follows the reference: Xavier-uniform weights and zero biases for linear layers, N(0, 0.02^2)
for embeddings and Fourier frequencies, LayerNorm (eps 1e-5) with unit scale and zero bias.
"""
from __future__ import annotations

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


class FourierEmbedding(nn.Module):
  """Fourier features of D continuous inputs (separate weights per input) plus categorical embeddings.

  x [..., D] -> [..., H]. Per input i: phi_i = [cos(2 pi f_i x_i), sin(2 pi f_i x_i), x_i] (2F+1),
  e_i = Linear(H)(ReLU(LN(Linear(H)(phi_i)))); out = Linear(H)(ReLU(LN(sum_i e_i + sum categorical))).
  """
  hidden: int
  num_inputs: int
  num_freq: int = 64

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
    ang = 2.0 * math.pi * x[..., None] * freqs  # [..., D, F]
    phi = jnp.concatenate([jnp.cos(ang), jnp.sin(ang), x[..., None]], -1)
    h = jnp.einsum("...di,dih->...dh", phi, w1) + b1
    mu = h.mean(-1, keepdims=True)
    var = ((h - mu) ** 2).mean(-1, keepdims=True)
    h = nn.relu((h - mu) * jax.lax.rsqrt(var + LN_EPS) * g1 + c1)
    e = jnp.einsum("...dh,dhk->...k", h, w2) + b2.sum(0)
    for c in categorical:
      e = e + c
    return dense(H)(nn.relu(layer_norm()(e)))


class GraphAttention(nn.Module):
  """QCNet-style gated graph attention over fixed-size neighbour sets (smart_catk.md 6.1).

  Targets x_dst [..., H]; source nodes src [N, H] (a flat node table; for self-attention the same
  nodes as the targets, flattened); neighbours nbr i32 [..., K] index rows of src; edge embeddings r [..., K, H];
  mask bool [..., K]. Self-attention shares one pre-LN for targets and sources; bipartite uses two.
  Keys/values are projected per source node and then gathered, so cost is O(N H + |x_dst| K H).
  """
  hidden: int
  num_heads: int
  head_dim: int
  dropout: float = 0.1
  bipartite: bool = False

  @nn.compact
  def __call__(self, x_dst, src, nbr, r, mask, deterministic: bool = True):
    nh, d = self.num_heads, self.head_dim
    nd = nh * d
    ln_dst = layer_norm("ln_dst")
    ln_src = layer_norm("ln_src") if self.bipartite else ln_dst
    xd = ln_dst(x_dst)
    xs = ln_src(src)
    rr = layer_norm("ln_r")(r)
    q = dense(nd, name="q")(xd).reshape(xd.shape[:-1] + (nh, d))
    k_node = dense(nd, use_bias=False, name="k")(xs)
    v_node = dense(nd, name="v")(xs)
    k = (k_node[nbr] + dense(nd, use_bias=False, name="k_r")(rr))
    v = (v_node[nbr] + dense(nd, name="v_r")(rr))
    k = k.reshape(k.shape[:-1] + (nh, d))
    v = v.reshape(v.shape[:-1] + (nh, d))
    scores = jnp.einsum("...hd,...khd->...kh", q, k) / math.sqrt(d)
    alpha = masked_softmax(scores, mask[..., None], axis=-2)
    alpha = nn.Dropout(self.dropout)(alpha, deterministic=deterministic)
    agg = jnp.einsum("...kh,...khd->...hd", alpha, v).reshape(xd.shape[:-1] + (nd,))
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
