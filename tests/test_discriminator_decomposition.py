"""The discriminators' dependency structure, bit for bit: S^i sees agent i and the map only, I^ij
agents i and j only; PS-GAIL with k neighbours sees a 6th neighbour only when k allows."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.models import discriminator as dl
from decompgail_jax.models.agent_decoder import AgentInputs
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.testing import tiny_setup

CFG = dl.DiscConfig(kind="decomposed", hidden_dim=32, num_heads=4, head_dim=8, num_freq_bands=8, mlp_embed_width=32,
                    mlp_width=32, num_temporal_layers=2, num_map_layers=1, num_blocks=1, time_window=4,
                    pl2a_radius=30.0, k_map_agent=8, a2a_radius=200.0, k_neighbours=0)


@pytest.fixture(scope="module")
def setup():
  s = tiny_setup(num_agents=6, num_real_agents=6, num_map=24)
  mf = s.model.apply(s.params, s.map_tokens, method=SmartPolicy.encode_map)
  inp = s.agents.replace(valid=jnp.ones_like(s.agents.valid))  # every agent valid at every step
  disc = dl.make_discriminator(CFG)
  params = dl.init_params(disc, 3, mf, inp)
  run = jax.jit(lambda p, m, i: disc.apply({"params": p}, m, i))
  return mf, inp, params, run


def _perturb_agent(inp: AgentInputs, k: int, move: bool) -> AgentInputs:
  """Agent k gets another heading, token boxes, type and size (and a position when `move`)."""
  rng = np.random.default_rng(5)
  pos = inp.pos.at[k].add(jnp.asarray([3.0, -2.0])) if move else inp.pos
  return inp.replace(pos=pos, heading=inp.heading.at[k].add(0.7),
                     token_box=inp.token_box.at[k].set(jnp.asarray(rng.normal(size=inp.token_box.shape[1:]), jnp.float32)),
                     agent_type=inp.agent_type.at[k].set(2), shape=inp.shape.at[k].set(jnp.asarray([1.8, 0.8, 1.5])))


def _perturb_map(mf: MapFeatures) -> MapFeatures:
  rng = np.random.default_rng(9)
  return mf.replace(feat=mf.feat + jnp.asarray(rng.normal(size=mf.feat.shape), jnp.float32),
                    pos=mf.pos + 1.5, theta=mf.theta + 0.3)


def test_scene_realism_ignores_other_agents(setup):
  mf, inp, params, run = setup
  k = 2
  a = jax.device_get(run(params, mf, inp))
  b = jax.device_get(run(params, mf, _perturb_agent(inp, k, move=True)))
  others = np.arange(inp.valid.shape[0]) != k
  np.testing.assert_array_equal(a.scene_logit[others], b.scene_logit[others])
  assert np.abs(a.scene_logit[k] - b.scene_logit[k]).max() > 1e-4  # agent k itself changed
  c = jax.device_get(run(params, _perturb_map(mf), inp))
  assert np.abs(a.scene_logit - c.scene_logit).max() > 1e-4  # ... and the map matters


def test_interaction_realism_sees_only_its_pair(setup):
  mf, inp, params, run = setup
  k = 2
  a = jax.device_get(run(params, mf, inp))
  b = jax.device_get(run(params, mf, _perturb_agent(inp, k, move=False)))  # same positions: same slots
  np.testing.assert_array_equal(a.pairs.idx, b.pairs.idx)
  A = inp.valid.shape[0]
  ego = np.arange(A)[:, None, None] != k
  third = ego & (a.pairs.idx != k) & a.pairs.mask
  assert third.sum() > 0
  np.testing.assert_array_equal(a.inter_logit[third], b.inter_logit[third])
  with_k = a.pairs.mask & ~third
  assert np.abs(a.inter_logit[with_k] - b.inter_logit[with_k]).max() > 1e-4
  c = jax.device_get(run(params, _perturb_map(mf), inp))  # the map never enters I
  np.testing.assert_array_equal(a.inter_logit, c.inter_logit)


def _line_scene(A: int = 7, T: int = 6):
  """Ego 0 at the origin, agent j at (5 j, 0) for j = 1..6, static, all valid (6th neighbour: agent 6)."""
  rng = np.random.default_rng(0)
  pos = np.zeros((A, T, 2), np.float32)
  pos[:, :, 0] = 5.0 * np.arange(A)[:, None]
  inp = AgentInputs(pos=jnp.asarray(pos), heading=jnp.zeros((A, T)), valid=jnp.ones((A, T), bool),
                    token_box=jnp.asarray(rng.normal(size=(A, T, 8)), jnp.float32), agent_type=jnp.zeros((A,), jnp.int32),
                    shape=jnp.tile(jnp.asarray([[4.5, 1.9, 1.6]]), (A, 1)))
  M = 8
  mf = MapFeatures(feat=jnp.asarray(rng.normal(size=(M, 32)), jnp.float32),
                   pos=jnp.asarray(rng.uniform(-20, 40, (M, 2)), jnp.float32), theta=jnp.zeros((M,)),
                   mask=jnp.ones((M,), bool))
  return mf, inp


@pytest.mark.parametrize("k, sees_sixth", [(5, False), (10, True), (0, True)])
def test_ps_gail_neighbour_count(k, sees_sixth):
  cfg = dataclasses.replace(CFG, kind="ps_gail", num_blocks=1, a2a_radius=60.0, k_neighbours=k)
  disc = dl.make_discriminator(cfg)
  mf, inp = _line_scene()
  params = dl.init_params(disc, 1, mf, inp)
  run = jax.jit(lambda i: disc.apply({"params": params}, mf, i).scene_logit)
  pert = inp.replace(heading=inp.heading.at[6].set(1.0), token_box=inp.token_box.at[6].add(1.0))
  a, b = np.asarray(run(inp)[0]), np.asarray(run(pert)[0])
  if sees_sixth:
    assert np.abs(a - b).max() > 1e-5
  else:
    np.testing.assert_array_equal(a, b)
  # The 5th neighbour is always in the set.
  pert5 = inp.replace(heading=inp.heading.at[5].set(1.0), token_box=inp.token_box.at[5].add(1.0))
  assert np.abs(a - np.asarray(run(pert5)[0])).max() > 1e-5


@pytest.mark.parametrize("kind", ["decomposed", "ps_gail"])
def test_tabled_edge_embeddings_match_exact(setup, kind):
  """The default 1024-point edge-embedding tables give the per-edge (exact) scores to 1e-3 of their
  scale, with the same parameters (and not bit for bit: the tables are really used)."""
  mf, inp, _, _ = setup
  scores = {}
  for n in (0, 1024):
    disc = dl.make_discriminator(dataclasses.replace(CFG, kind=kind, rel_table_points=n))
    params = dl.init_params(disc, 3, mf, inp)  # the same tree (and values) for every n
    out = jax.device_get(jax.jit(lambda p, m, i: disc.apply({"params": p}, m, i))(params, mf, inp))
    scores[n] = np.concatenate([out.scene_logit.ravel()] + ([out.inter_logit.ravel()] if kind == "decomposed" else []))
  scale = np.abs(scores[0]).max()
  assert scale > 1e-2
  err = np.abs(scores[1024] - scores[0]).max()
  assert 0 < err < 1e-3 * scale


@pytest.mark.parametrize("kind", ["ps_gail", "decomposed"])
def test_runtime_neighbour_cap_equals_static_k(kind):
  """`disc.runtime_k`: the all-agents set capped at run time (one program for every cap) scores as
  k_neighbours=5 does, to float rounding (the masked slots add zeros in another order); the
  no-cap value is the all-agents set bit for bit."""
  cfg = dataclasses.replace(CFG, kind=kind, num_blocks=1, a2a_radius=60.0)
  static, full = (dl.make_discriminator(dataclasses.replace(cfg, k_neighbours=k)) for k in (5, 0))
  mf, inp = _line_scene()
  params = dl.init_params(full, 1, mf, inp)  # the tree does not depend on k
  five = jax.device_get(jax.jit(lambda i: static.apply({"params": params}, mf, i))(inp))
  capped = jax.jit(lambda i, cap: full.apply({"params": params}, mf, i, cap))
  a, nocap = (jax.device_get(capped(inp, jnp.int32(c))) for c in (5, np.iinfo(np.int32).max))
  every = jax.device_get(jax.jit(lambda i: full.apply({"params": params}, mf, i))(inp))
  np.testing.assert_allclose(a.scene_logit, five.scene_logit, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(a.pairs.mask[..., :5], five.pairs.mask)
  np.testing.assert_array_equal(a.pairs.idx[..., :5], five.pairs.idx)
  assert not a.pairs.mask[..., 5:].any() and every.pairs.mask[..., 5:].any()
  if kind == "decomposed":
    m = five.pairs.mask
    np.testing.assert_allclose(a.inter_logit[..., :5][m], five.inter_logit[m], rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(nocap.scene_logit, every.scene_logit)
  if kind == "ps_gail":  # the 6th neighbour moves PS-GAIL's scores: the cap really cut it
    assert np.abs(a.scene_logit - every.scene_logit).max() > 1e-5
