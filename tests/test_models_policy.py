"""Properties of the SMART policy (nano preset at test sizes): SE(2) invariance, masking, causality,
batching and cached incremental steps == full recomputation."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.models import policy as pol
from decompgail_jax.models.testing import tiny_setup


# nano widths, 1 map layer and 2 agent blocks: every property is per layer, and compiles stay short
SMALL = dict(num_map_layers=1, num_agent_layers=2)


@pytest.fixture(scope="module")
def setup():
  return tiny_setup(**SMALL)


@pytest.fixture(scope="module")
def fns(setup):
  m = setup.model
  enc = jax.jit(lambda p, mt: m.apply(p, mt, method=pol.SmartPolicy.encode_map))
  fwd_mf = jax.jit(lambda p, mf, ai: m.apply(p, mf, ai, method=pol.SmartPolicy.forward))
  step = jax.jit(lambda p, mf, c, s: m.apply(p, mf, c, s, method=pol.SmartPolicy.step))
  return enc, fwd_mf, step


@pytest.fixture(scope="module")
def fwd(fns):
  enc, fwd_mf, _ = fns
  return lambda p, mt, ai: fwd_mf(p, enc(p, mt), ai)


def _rigid(setup, phi, shift):
  """The whole scene rotated by phi about the origin and translated by shift."""
  c, s = np.cos(phi), np.sin(phi)
  R = jnp.array([[c, -s], [s, c]], jnp.float32)
  rot = lambda p: p @ R.T + jnp.asarray(shift, jnp.float32)
  wrap = lambda a: (a + phi + np.pi) % (2 * np.pi) - np.pi
  ai, mt = setup.agents, setup.map_tokens
  ai2 = dataclasses.replace(ai, pos=rot(ai.pos), heading=wrap(ai.heading))
  mt2 = dataclasses.replace(mt, pos=rot(mt.pos), theta=wrap(mt.theta))
  return mt2, ai2


def test_rigid_motion_leaves_logits_unchanged(setup, fwd):
  out = fwd(setup.params, setup.map_tokens, setup.agents)
  valid = np.asarray(setup.agents.valid)
  assert valid.sum() > 40
  for phi, shift in [(0.7, (0.0, 0.0)), (-2.5, (130.0, -75.0))]:
    mt2, ai2 = _rigid(setup, phi, shift)
    out2 = fwd(setup.params, mt2, ai2)
    # float32 rounding of global coordinates (~1e-5 m at 100 m) is the only difference
    np.testing.assert_allclose(np.asarray(out2.logits)[valid], np.asarray(out.logits)[valid], atol=2e-3, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(out2.value)[valid], np.asarray(out.value)[valid], atol=2e-3, rtol=1e-3)


def test_padding_and_invalid_entries_do_not_leak(setup, fwd):
  out = fwd(setup.params, setup.map_tokens, setup.agents)
  ai, mt = setup.agents, setup.map_tokens
  valid = np.asarray(ai.valid)
  assert not valid[5].any()  # agent 5 is padding
  # garbage in the padded agent, in invalid steps, and in masked-out map tokens
  rng = np.random.default_rng(1)
  inv = ~ai.valid
  ai2 = dataclasses.replace(
      ai, pos=jnp.where(inv[..., None], rng.normal(0, 50, ai.pos.shape), ai.pos).astype(jnp.float32),
      heading=jnp.where(inv, 3.0, ai.heading), token_box=jnp.where(inv[..., None], 7.0, ai.token_box))
  mask = np.asarray(mt.mask).copy()
  mask[[3, 11]] = False
  mt_a = dataclasses.replace(mt, mask=jnp.asarray(mask))
  mt_b = dataclasses.replace(mt_a, pos=jnp.asarray(mt_a.pos).at[jnp.array([3, 11])].set(5.0),
                             shape=jnp.asarray(mt_a.shape).at[jnp.array([3, 11])].set(9.0))
  o_a = fwd(setup.params, mt_a, ai)
  o_b = fwd(setup.params, mt_b, ai2)
  np.testing.assert_array_equal(np.asarray(o_b.logits)[valid], np.asarray(o_a.logits)[valid])
  assert not np.allclose(np.asarray(o_a.logits)[valid], np.asarray(out.logits)[valid])  # the mask matters


def test_extra_padding_rows_do_not_change_outputs(setup, fwd):
  out = fwd(setup.params, setup.map_tokens, setup.agents)
  ai, mt = setup.agents, setup.map_tokens
  padA = lambda x, v=0: jnp.concatenate([x, jnp.full((3,) + x.shape[1:], v, x.dtype)], 0)
  ai2 = pol.AgentInputs(pos=padA(ai.pos), heading=padA(ai.heading), valid=padA(ai.valid, False),
                        token_box=padA(ai.token_box), agent_type=padA(ai.agent_type), shape=padA(ai.shape))
  mt2 = jax.tree.map(lambda x: jnp.concatenate([x, jnp.zeros((5,) + x.shape[1:], x.dtype)], 0), mt)
  out2 = fwd(setup.params, mt2, ai2)
  valid = np.asarray(ai.valid)
  np.testing.assert_allclose(np.asarray(out2.logits)[:6][valid], np.asarray(out.logits)[valid], atol=1e-5)


def test_causality(setup, fwd):
  out = fwd(setup.params, setup.map_tokens, setup.agents)
  ai = setup.agents
  t0 = 9
  late = (jnp.arange(18) > t0)[None]
  ai2 = dataclasses.replace(ai, pos=jnp.where(late[..., None], ai.pos + 3.0, ai.pos),
                            heading=jnp.where(late, ai.heading + 1.0, ai.heading),
                            token_box=jnp.where(late[..., None], ai.token_box * 0.5, ai.token_box),
                            valid=jnp.where(late, ~ai.valid, ai.valid))
  out2 = fwd(setup.params, setup.map_tokens, ai2)
  np.testing.assert_array_equal(np.asarray(out2.logits[:, :t0 + 1]), np.asarray(out.logits[:, :t0 + 1]))
  for f in ("temp", "map", "agent"):
    np.testing.assert_array_equal(np.asarray(getattr(out2, f)[:, :, :t0 + 1]), np.asarray(getattr(out, f)[:, :, :t0 + 1]))
  assert not np.allclose(np.asarray(out2.logits[:, t0 + 1:]), np.asarray(out.logits[:, t0 + 1:]))


def test_batch_of_scenes_equals_each_alone(setup, fwd):
  other = tiny_setup(seed=3, **SMALL)
  both = jax.tree.map(lambda a, b: jnp.stack([a, b]), (setup.map_tokens, setup.agents),
                      (other.map_tokens, other.agents))
  outs = jax.jit(jax.vmap(setup.model.apply, in_axes=(None, 0, 0)))(setup.params, *both)
  for i, s in enumerate((setup, other)):
    alone = fwd(setup.params, s.map_tokens, s.agents)
    v = np.asarray(s.agents.valid)
    np.testing.assert_allclose(np.asarray(outs.logits[i])[v], np.asarray(alone.logits)[v], atol=1e-5, rtol=1e-5)


def test_cached_step_equals_full_recomputation(setup, fns):
  enc, fwd_mf, step = fns
  params, ai, cfg = setup.params, setup.agents, setup.cfg
  mf = enc(params, setup.map_tokens)
  full = fwd_mf(params, mf, ai)
  cache = pol.init_cache(cfg, ai.agent_type, ai.shape)
  v = np.asarray(ai.valid)
  worst = 0.0
  for t in range(18):
    new = pol.AgentStepInputs(pos=ai.pos[:, t], heading=ai.heading[:, t], valid=ai.valid[:, t],
                              token_box=ai.token_box[:, t])
    o, cache = step(params, mf, cache, new)
    vt = v[:, t]
    for f in ("logits", "value"):
      a, b = np.asarray(getattr(o, f))[vt], np.asarray(getattr(full, f)[:, t])[vt]
      worst = max(worst, float(np.abs(a - b).max()))
    for f in ("temp", "map", "agent"):
      a, b = np.asarray(getattr(o, f))[:, vt], np.asarray(getattr(full, f)[:, :, t])[:, vt]
      worst = max(worst, float(np.abs(a - b).max()))
    np.testing.assert_array_equal(np.asarray(o.logits.argmax(-1))[vt], np.asarray(full.logits[:, t].argmax(-1))[vt])
    np.testing.assert_array_equal(np.asarray(o.graph.a2a_idx)[vt], np.asarray(full.graph.a2a_idx[:, t])[vt])
  # same formulas on differently shaped arrays: equal up to float32 summation order (~1e-6 relative)
  assert worst < 1e-4, worst
  # the prefill cache built from a teacher-forced output equals the stepped cache
  pre = pol.cache_from_output(cfg, full, ai)
  np.testing.assert_array_equal(np.asarray(pre.valid), np.asarray(cache.valid))
  np.testing.assert_allclose(np.asarray(pre.feats), np.asarray(cache.feats), atol=1e-4)
  np.testing.assert_array_equal(np.asarray(pre.pos), np.asarray(cache.pos))


def test_shapes_and_finiteness(setup, fwd):
  out = fwd(setup.params, setup.map_tokens, setup.agents)
  c = setup.cfg
  assert out.logits.shape == (6, 18, c.vocab_size)
  assert out.value.shape == (6, 18)
  assert out.temp.shape == out.map.shape == out.agent.shape == (c.num_agent_layers, 6, 18, c.hidden_dim)
  assert out.graph.a2a_idx.shape == (6, 18, min(c.k_agent_agent, 6))
  assert np.isfinite(np.asarray(out.logits)).all()
