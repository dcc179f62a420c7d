"""Map-token features: each piece's 3 points in its own frame."""
import jax.numpy as jnp
import numpy as np

from decompgail_jax.tokens.map import piece_shape


def test_piece_shape_golden_and_invariant():
  th = 0.6
  u = np.array([np.cos(th), np.sin(th)])
  n = np.array([-np.sin(th), np.cos(th)])
  # a piece bending left: 2.5 m ahead, then 2.5 m ahead and 1 m left
  pts = np.stack([np.zeros(2), 2.5 * u, 5.0 * u + 1.0 * n]) + np.array([500.0, -20.0])
  f = np.asarray(piece_shape(jnp.asarray(pts, jnp.float32), jnp.float32(th)))
  np.testing.assert_allclose(f, [0, 0, 2.5, 0, 5.0, 1.0], atol=1e-4)
  R = np.array([[np.cos(2.0), -np.sin(2.0)], [np.sin(2.0), np.cos(2.0)]])
  f2 = np.asarray(piece_shape(jnp.asarray(pts @ R.T + 7.0, jnp.float32), jnp.float32(th + 2.0)))
  np.testing.assert_allclose(f2, f, atol=1e-3)
