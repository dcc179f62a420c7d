"""`ModelConfig.attention`: GraphAttention's per-edge keys / values == its associative form (same
parameters, float rounding), for one layer and for the whole policy; the field's default and check."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.models import policy as pol
from decompgail_jax.models.layers import GraphAttention, edge_pair, gather_standardized, standardize
from decompgail_jax.models.presets import ModelConfig, model_config
from decompgail_jax.models.testing import tiny_setup


def _layer_inputs(rng, bipartite):
  x = jnp.asarray(rng.normal(size=(5, 16)), jnp.float32)
  src = jnp.asarray(rng.normal(size=(7, 16)) * 3 + 1, jnp.float32) if bipartite else x
  nbr = jnp.asarray(rng.integers(0, src.shape[0], (5, 3)), jnp.int32)
  r = jnp.asarray(rng.normal(size=(5, 3, 12)) * 2, jnp.float32)  # edge width R != H
  mask = jnp.array([[True, True, True], [True, False, True], [False, False, False], [False, True, False],
                    [True, True, False]])
  return x, gather_standardized(src, nbr), standardize(r), mask


@pytest.mark.parametrize("bipartite", [False, True])
def test_per_edge_equals_associative_layer(bipartite):
  rng = np.random.default_rng(5)
  x, src_hat, r_hat, mask = _layer_inputs(rng, bipartite)
  assoc = GraphAttention(16, 4, 4, dropout=0.3, bipartite=bipartite, attention="associative")
  per_edge = dataclasses.replace(assoc, attention="per_edge")
  p = assoc.init(jax.random.key(0), x, src_hat, r_hat, mask)
  assert jax.tree.structure(p) == jax.tree.structure(jax.eval_shape(per_edge.init, jax.random.key(0), x, src_hat,
                                                                    r_hat, mask))
  # non-trivial LayerNorm affine parameters and biases, so every re-associated term matters
  p = jax.tree.map(lambda a: a + jnp.asarray(rng.normal(size=a.shape) * 0.3, jnp.float32), p)
  for kw in ({}, {"deterministic": False, "rngs": {"dropout": jax.random.key(1)}}):  # the same dropout masks
    a = np.asarray(assoc.apply(p, x, src_hat, r_hat, mask, **kw))
    b = np.asarray(per_edge.apply(p, x, src_hat, r_hat, mask, **kw))
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    paired = per_edge.apply(p, x, edge_pair(src_hat, r_hat), None, mask, **kw)
    np.testing.assert_array_equal(np.asarray(paired), b)
  # a target without neighbours gets nothing from the edges in both forms
  loss = lambda m: (lambda q: jnp.sum(jnp.tanh(m.apply(q, x, src_hat, r_hat, mask))))
  ga, gb = jax.grad(loss(assoc))(p), jax.grad(loss(per_edge))(p)
  for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
    np.testing.assert_allclose(v, u, rtol=1e-4, atol=1e-5)


def test_policy_logits_per_edge_equal_associative():
  s = tiny_setup(num_map_layers=1, num_agent_layers=2)
  other = pol.SmartPolicy(dataclasses.replace(s.cfg, attention="per_edge"))
  assert s.cfg.attention == "associative"
  shapes = lambda m: jax.tree.map(lambda a: (a.shape, a.dtype),
                                  jax.eval_shape(m.init, jax.random.key(0), s.map_tokens, s.agents))
  assert shapes(other) == shapes(s.model)  # the same parameter tree: checkpoints restore into either

  def fwd(m):
    f = jax.jit(lambda p, mt, ai: m.apply(p, m.apply(p, mt, method=pol.SmartPolicy.encode_map), ai,
                                          method=pol.SmartPolicy.forward))
    return f(s.params, s.map_tokens, s.agents)
  a, b = fwd(s.model), fwd(other)
  valid = np.asarray(s.agents.valid)
  scale = float(np.abs(np.asarray(a.logits)[valid]).max())
  np.testing.assert_allclose(np.asarray(b.logits)[valid], np.asarray(a.logits)[valid], rtol=1e-4, atol=1e-4 * scale)
  np.testing.assert_allclose(np.asarray(b.value)[valid], np.asarray(a.value)[valid], rtol=1e-4, atol=1e-4)


def test_attention_field_default_and_check():
  stored = model_config("nano").to_dict()
  del stored["attention"]  # a checkpoint's config written before the field existed
  assert ModelConfig.from_config(stored).attention == "associative"
  assert ModelConfig.from_config(stored) == ModelConfig.from_config(model_config("nano"))
  with pytest.raises(ValueError, match=r"^model.attention='fast': choose from associative, per_edge$"):
    ModelConfig(attention="fast")
