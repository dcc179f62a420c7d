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


def test_map_tokens_with_templates_take_the_nearest_template():
  """model.map_tokens = "templates": each piece becomes the template whose points 0, 5, 10 are
  nearest its own 3 points (22 numbers); padding stays zero; without templates, 6 numbers."""
  from decompgail_jax.data.scene import dummy_scene
  from decompgail_jax.tokens.map import map_tokens
  from decompgail_jax.tokens.map_templates import SAMPLE_POINTS, arc_templates
  scene = dummy_scene(np.random.default_rng(1), max_agents=4, max_map_tokens=12, num_real_agents=2)
  scene = scene.replace(map_mask=jnp.arange(12) < 9)  # 3 padding pieces
  t = arc_templates()
  plain, tpl = map_tokens(scene), map_tokens(scene, jnp.asarray(t))
  assert plain.shape.shape == (12, 6) and tpl.shape.shape == (12, 22)
  mask = np.asarray(scene.map_mask)
  assert mask.any() and not mask.all()
  for m in np.where(mask)[0]:
    d = ((t[:, list(SAMPLE_POINTS)].reshape(-1, 6) - np.asarray(plain.shape[m])) ** 2).sum(-1)
    np.testing.assert_array_equal(np.asarray(tpl.shape[m]), t[d.argmin()].reshape(22))
  np.testing.assert_array_equal(np.asarray(tpl.shape)[~mask], 0.0)


def test_arc_templates_are_arcs():
  from decompgail_jax.tokens.map_templates import arc_templates
  t = arc_templates().astype(np.float64)
  assert t.shape == (1024, 11, 2)
  np.testing.assert_array_equal(t[:, 0], 0.0)
  step = np.linalg.norm(np.diff(t, axis=1), axis=-1)  # chords of equal arcs are equal
  np.testing.assert_allclose(step, np.broadcast_to(step[:, :1], step.shape), rtol=1e-4)
  np.testing.assert_allclose(step.sum(1), np.repeat(np.linspace(1.0, 5.5, 32), 32), rtol=1e-2)
