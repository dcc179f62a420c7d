"""Layers: masked softmax, neighbour selection, relative poses, graph attention masking, dropout."""
import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.models.graph import nearest, rel_pose
from decompgail_jax.models.layers import GraphAttention, masked_softmax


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


def test_graph_attention_masking_and_dropout():
  layer = GraphAttention(16, 2, 4, dropout=0.5)
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(3, 16)), jnp.float32)
  nbr = jnp.array([[1, 2], [0, 2], [0, 1]])
  r = jnp.asarray(rng.normal(size=(3, 2, 16)), jnp.float32)
  mask = jnp.array([[True, True], [True, False], [False, False]])
  p = layer.init(jax.random.key(0), x, x, nbr, r, mask)
  out = layer.apply(p, x, x, nbr, r, mask)
  # a masked source changes nothing; with no sources, node 2 does not depend on the others at all
  x2 = x.at[2].set(x[2] + 0.0).at[0].set(x[0] * 3.0)
  out2 = layer.apply(p, x2, x2, nbr, r.at[1, 1].set(99.0), mask)
  np.testing.assert_array_equal(np.asarray(out2[2]), np.asarray(out[2]))
  np.testing.assert_array_equal(np.asarray(layer.apply(p, x, x, nbr, r.at[1, 1].set(99.0), mask)[1]),
                                np.asarray(out[1]))
  d1 = layer.apply(p, x, x, nbr, r, mask, deterministic=False, rngs={"dropout": jax.random.key(1)})
  d1b = layer.apply(p, x, x, nbr, r, mask, deterministic=False, rngs={"dropout": jax.random.key(1)})
  np.testing.assert_array_equal(np.asarray(d1), np.asarray(d1b))
  assert not np.allclose(np.asarray(d1), np.asarray(out))
