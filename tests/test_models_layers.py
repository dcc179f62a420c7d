"""Layers: masked softmax, neighbour selection, relative poses, graph attention masking, dropout."""
import jax
import pytest
import jax.numpy as jnp
import numpy as np

from decompgail_jax.models.graph import nearest, rel_pose
from decompgail_jax.models.layers import GraphAttention, edge_pair, gather_standardized, masked_softmax, standardize


def test_masked_softmax():
  x = jnp.array([[1.0, 2.0, 3.0], [5.0, -1e4, 0.0], [1.0, 2.0, 3.0]])
  m = jnp.array([[True, True, True], [True, False, True], [False, False, False]])
  p = np.asarray(masked_softmax(x, m))
  np.testing.assert_allclose(p[0], np.exp([1, 2, 3]) / np.exp([1, 2, 3]).sum(), rtol=1e-6)
  np.testing.assert_allclose(p[1], [1 / (1 + np.exp(-5)), 0.0, np.exp(-5) / (1 + np.exp(-5))], rtol=1e-6)
  np.testing.assert_array_equal(p[2], 0.0)  # fully masked row aggregates nothing
  g = jax.grad(lambda z: masked_softmax(z, m).sum())(x)
  assert np.isfinite(np.asarray(g)).all()


def test_nearest_and_rel_pose_golden():
  src = jnp.array([[0.0, 0.0], [3.0, 0.0], [1.0, 0.0], [0.0, 9.0]])
  idx, mask = nearest(jnp.array([[0.0, 0.5]]), src, jnp.array([[True, True, True, False]]), k=3, radius=3.1)
  # distances 0.5, 3.04, 1.12, (not allowed): nearest first
  assert idx.tolist() == [[0, 2, 1]] and mask.tolist() == [[True, True, True]]
  idx, mask = nearest(jnp.array([[0.0, 0.5]]), src, jnp.array([[True, True, True, False]]), k=3, radius=2.0)
  assert mask.tolist() == [[True, True, False]]
  # source (1, 1) heading pi seen from (0, 0) heading pi/2: 1.414 m, 45 deg to the right, +pi/2
  r = np.asarray(rel_pose(jnp.array([1.0, 1.0]), jnp.float32(np.pi), jnp.zeros(2), jnp.float32(np.pi / 2)))
  np.testing.assert_allclose(r, [np.sqrt(2), -np.pi / 4, np.pi / 2], atol=1e-6)


def _attend(layer, p, x, src, nbr, r, mask, **kw):
  return layer.apply(p, x, gather_standardized(src, nbr), standardize(r), mask, **kw)


def test_graph_attention_masking_and_dropout():
  layer = GraphAttention(16, 2, 4, dropout=0.5)
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(3, 16)), jnp.float32)
  nbr = jnp.array([[1, 2], [0, 2], [0, 1]])
  r = jnp.asarray(rng.normal(size=(3, 2, 16)), jnp.float32)
  mask = jnp.array([[True, True], [True, False], [False, False]])
  p = layer.init(jax.random.key(0), x, gather_standardized(x, nbr), standardize(r), mask)
  out = _attend(layer, p, x, x, nbr, r, mask)
  # a masked source changes nothing; with no sources, node 2 does not depend on the others at all
  x2 = x.at[2].set(x[2] + 0.0).at[0].set(x[0] * 3.0)
  out2 = _attend(layer, p, x2, x2, nbr, r.at[1, 1].set(99.0), mask)
  np.testing.assert_array_equal(np.asarray(out2[2]), np.asarray(out[2]))
  np.testing.assert_array_equal(np.asarray(_attend(layer, p, x, x, nbr, r.at[1, 1].set(99.0), mask)[1]),
                                np.asarray(out[1]))
  d1 = _attend(layer, p, x, x, nbr, r, mask, deterministic=False, rngs={"dropout": jax.random.key(1)})
  d1b = _attend(layer, p, x, x, nbr, r, mask, deterministic=False, rngs={"dropout": jax.random.key(1)})
  np.testing.assert_array_equal(np.asarray(d1), np.asarray(d1b))
  assert not np.allclose(np.asarray(d1), np.asarray(out))


def test_bc_dropout_key_is_rbg_deterministic_and_drops():
  """BC's dropout masks come from an "rbg" key (smart_task.dropout_key: XLA's bit generator, not an
  inlined Threefry): the same key gives the same masks, another key others, at the layer's rate."""
  from decompgail_jax.train.smart_task import dropout_key
  k = dropout_key(jax.random.key(3))
  assert str(jax.random.key_impl(k)) == "rbg"
  k3 = jax.random.key(3)
  assert dropout_key(k3, "threefry") is k3  # train.dropout_prng=threefry: the step's own key
  from decompgail_jax.errors import UserError
  with pytest.raises(UserError, match="train.dropout_prng='philox'"):
    dropout_key(jax.random.key(3), "philox")
  keep = np.asarray(jax.jit(lambda kk: jax.random.bernoulli(kk, 0.9, (200_000,)))(k))
  assert abs(keep.mean() - 0.9) < 0.005
  layer = GraphAttention(16, 2, 4, dropout=0.5)
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(3, 16)), jnp.float32)
  nbr = jnp.array([[1, 2], [0, 2], [0, 1]])
  r = jnp.asarray(rng.normal(size=(3, 2, 16)), jnp.float32)
  mask = jnp.ones((3, 2), bool)
  p = layer.init(jax.random.key(0), x, gather_standardized(x, nbr), standardize(r), mask)
  run = lambda key: np.asarray(_attend(layer, p, x, x, nbr, r, mask, deterministic=False, rngs={"dropout": key}))
  a, b, c = run(k), run(dropout_key(jax.random.key(3))), run(dropout_key(jax.random.key(4)))
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, c) and not np.allclose(a, np.asarray(_attend(layer, p, x, x, nbr, r, mask)))


def _reference_attention(p, x, src, nbr, r, mask, bipartite, nh, d):
  """The layer written the direct way in numpy (float64): per-edge keys and values, then softmax."""
  P = {k: {n: np.asarray(v, np.float64) for n, v in sub.items()} for k, sub in p["params"].items()}
  ln = lambda z, n: (z - z.mean(-1, keepdims=True)) / np.sqrt(z.var(-1, keepdims=True) + 1e-5) * P[n]["scale"] + P[n]["bias"]
  lin = lambda z, n: z @ P[n]["kernel"] + P[n].get("bias", 0.0)
  x, src, r = (np.asarray(a, np.float64) for a in (x, src, r))
  xd, xs, rr = ln(x, "ln_dst"), ln(src, "ln_src" if bipartite else "ln_dst"), ln(r, "ln_r")
  q = lin(xd, "q").reshape(-1, nh, d)
  k = (lin(xs, "k")[nbr] + lin(rr, "k_r")).reshape(nbr.shape + (nh, d))
  v = (lin(xs, "v")[nbr] + lin(rr, "v_r")).reshape(nbr.shape + (nh, d))
  s = np.einsum("nhd,nkhd->nkh", q, k) / np.sqrt(d)
  s = np.where(mask[..., None], s, -np.inf)
  e = np.where(mask[..., None], np.exp(s - s.max(1, keepdims=True, initial=-1e30)), 0.0)
  a = e / np.maximum(e.sum(1, keepdims=True), 1e-300)
  agg = np.einsum("nkh,nkhd->nhd", a, v).reshape(len(x), nh * d)
  gate = 1 / (1 + np.exp(-lin(np.concatenate([agg, xd], -1), "gate")))
  y = x + ln(lin(agg + gate * (lin(xd, "self") - agg), "out"), "ln_post")
  return y + ln(lin(np.maximum(lin(ln(y, "ln_ff_pre"), "ff1"), 0.0), "ff2"), "ln_ff_post")


def test_graph_attention_equals_direct_keys_and_values():
  # The layer never forms per-edge keys / values (LN and projections re-associated); it must equal
  # the direct formula, with non-trivial LayerNorm affine parameters and biases, to float32 rounding.
  rng = np.random.default_rng(3)
  for bipartite in (False, True):
    layer = GraphAttention(16, 4, 4, dropout=0.0, bipartite=bipartite)
    x = jnp.asarray(rng.normal(size=(5, 16)), jnp.float32)
    src = jnp.asarray(rng.normal(size=(7, 16)) * 3 + 1, jnp.float32) if bipartite else x
    nbr = jnp.asarray(rng.integers(0, src.shape[0], (5, 3)), jnp.int32)
    r = jnp.asarray(rng.normal(size=(5, 3, 16)) * 2, jnp.float32)
    mask = jnp.array([[True, True, True], [True, False, True], [False, False, False], [False, True, False],
                      [True, True, False]])
    p = layer.init(jax.random.key(0), x, gather_standardized(src, nbr), standardize(r), mask)
    p = jax.tree.map(lambda a: a + jnp.asarray(rng.normal(size=a.shape) * 0.3, jnp.float32), p)
    got = np.asarray(_attend(layer, p, x, src, nbr, r, mask))
    want = _reference_attention(p, x, src, np.asarray(nbr), r, np.asarray(mask), bipartite, 4, 4)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
    # sources and edges given as one edge_pair tensor: the same computation
    paired = layer.apply(p, x, edge_pair(gather_standardized(src, nbr), standardize(r)), None, mask)
    np.testing.assert_array_equal(np.asarray(paired), got)


def test_hermite_lookup_exact_on_integers_and_accurate_for_smooth_functions():
  from decompgail_jax.models.layers import TableAxis, hermite_lookup
  fn = lambda x: jnp.stack([jnp.sin(3.0 * x), x ** 3 - x, jnp.exp(-x * x)], -1)
  # integer inputs on a unit-spaced grid come back exactly (Hermite weights exactly 1 and 0)
  ints = jnp.arange(-6.0, 0.0)
  np.testing.assert_array_equal(jax.jit(hermite_lookup, static_argnums=(0, 1))(TableAxis(-6.0, -1.0, 6), fn, ints),
                                fn(ints))
  # smooth function, fine grid: O(h^4) error; outside the axis the input is clamped
  x = jax.random.uniform(jax.random.key(0), (500,), minval=-2.0, maxval=2.0)
  axis = TableAxis(-2.0, 2.0, 257)
  lookup = jax.jit(hermite_lookup, static_argnums=(0, 1))  # one compile per grid, not one per op
  err = np.abs(np.asarray(lookup(axis, fn, x) - fn(x))).max()
  assert err < 1e-6, err
  coarse = np.abs(np.asarray(lookup(TableAxis(-2.0, 2.0, 17), fn, x) - fn(x))).max()
  assert 1e-5 < coarse < 1e-2, coarse  # the error really depends on the grid
  np.testing.assert_allclose(lookup(axis, fn, jnp.array([5.0, -9.0])), fn(jnp.array([2.0, -2.0])),
                             atol=1e-6)
  # derivative with respect to x is continuous and close to fn's
  d = jax.jit(jax.vmap(jax.grad(lambda t: hermite_lookup(axis, fn, t[None])[0, 0])))(x)
  np.testing.assert_allclose(d, 3.0 * jnp.cos(3.0 * x), atol=2e-3)


def test_hermite_lookup_group_is_the_sum_of_single_lookups():
  from decompgail_jax.models.layers import TableAxis, hermite_lookup, hermite_lookup_group
  fns = [lambda x: jnp.stack([jnp.sin(3.0 * x), x ** 2], -1), lambda x: jnp.stack([jnp.exp(-x), jnp.cos(x)], -1)]
  axes = (TableAxis(-2.0, 2.0, 33), TableAxis(0.0, 5.0, 33))
  group = lambda grid: jnp.stack([fns[0](grid[0]), fns[1](grid[1])])
  x = jnp.stack([jax.random.uniform(jax.random.key(0), (200,), minval=-3.0, maxval=3.0),
                 jax.random.uniform(jax.random.key(1), (200,), minval=-1.0, maxval=6.0)], -1)  # some clamped
  got = jax.jit(lambda x: hermite_lookup_group(axes, group, x))(x)
  want = jax.jit(lambda x: hermite_lookup(axes[0], fns[0], x[:, 0]) + hermite_lookup(axes[1], fns[1], x[:, 1]))(x)
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match="different sizes"):
    hermite_lookup_group((axes[0], TableAxis(0.0, 1.0, 5)), group, x)


def test_fourier_embedding_table_matches_exact_values_and_gradients():
  import math

  from decompgail_jax.models.layers import FourierEmbedding, TableAxis
  n = 1024
  table = (TableAxis(0.0, 50.0, n), TableAxis(-math.pi, math.pi, n), TableAxis(-6.0, -1.0, 6))
  exact = FourierEmbedding(hidden=32, num_inputs=3, num_freq=16)
  tabled = FourierEmbedding(hidden=32, num_inputs=3, num_freq=16, table=table)
  k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
  x = jnp.stack([jax.random.uniform(k1, (300,), maxval=50.0),
                 jax.random.uniform(k2, (300,), minval=-math.pi, maxval=math.pi),
                 jax.random.randint(k3, (300,), -6, 0).astype(jnp.float32)], -1)
  params = jax.jit(exact.init)(jax.random.key(2), x)
  assert jax.tree.structure(params) == jax.tree.structure(jax.eval_shape(tabled.init, jax.random.key(2), x))
  # frequencies at the scale BC training reaches (|f| up to ~0.06, init std 0.02), so the embedding is nonlinear
  params = jax.tree_util.tree_map_with_path(
      lambda p, v: v * 3.0 if "freqs" in jax.tree_util.keystr(p) else v, params)
  ye, yt = jax.jit(exact.apply)(params, x), jax.jit(tabled.apply)(params, x)
  scale = float(jnp.abs(ye).max())
  assert float(jnp.abs(ye - yt).max()) < 1e-3 * scale
  loss = lambda m: (lambda p: jnp.sum(jnp.tanh(m.apply(p, x))))
  ge, gt = jax.jit(jax.grad(loss(exact)))(params), jax.jit(jax.grad(loss(tabled)))(params)
  for a, b in zip(jax.tree.leaves(ge), jax.tree.leaves(gt)):
    assert np.all(np.isfinite(b))
    # weights before the ReLU see ~0.3% errors: grid rows near a kink fall on its other side
    np.testing.assert_allclose(b, a, atol=1e-2 * float(jnp.abs(a).max()), rtol=0)
  with pytest.raises(ValueError, match="2 table axes for 3 inputs"):
    jax.eval_shape(FourierEmbedding(hidden=8, num_inputs=3, table=table[:2]).init, jax.random.key(0), x)
