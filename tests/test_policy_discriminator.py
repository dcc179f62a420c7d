"""PS-GAIL's policy-backbone discriminator (disc.backbone = "policy", configs/ps_gail.py:ROOT,policy_backbone):
it is the policy with a binary head in place of the action head (same features, bit for bit), its
backbone starts as the BC checkpoint's agent decoder, invalid nodes are masked, and one GAIL
iteration trains it. The tiny world (cache + BC checkpoint) is test_gail_train's fixture."""
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_gail_train import world  # noqa: F401  (the module-scoped tiny cache + BC checkpoint)

from decompgail_jax.configlib import load_config
from decompgail_jax.data.loader import SceneLoader
from decompgail_jax.models import discriminator as dl
from decompgail_jax.models import policy_discriminator as pd
from decompgail_jax.models.layers import MLPLayer
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.testing import tiny_setup
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import gail, mesh as mesh_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def setup():
  """A nano policy at test sizes (6 agent slots, 5 real: one padded) and a policy-backbone D whose
  neighbour set is the policy's own (k and radius of the model), with the policy's weights."""
  s = tiny_setup(num_agents=6, num_real_agents=5, num_map=24, k_agent_agent=5)
  cfg = dl.DiscConfig(kind="ps_gail", backbone="policy", mlp_width=16, a2a_radius=s.cfg.a2a_radius,
                      k_neighbours=s.cfg.k_agent_agent)
  disc = dl.make_discriminator(cfg, s.cfg)
  pparams = s.params["params"]
  mf = jax.jit(lambda p, mt: s.model.apply({"params": p}, mt, method=SmartPolicy.encode_map))(pparams, s.map_tokens)
  dparams = pd.init_from_policy(dl.init_params(disc, 1, mf, s.agents), pparams)
  apply = jax.jit(lambda p, m, a: disc.apply({"params": p}, m, a))
  return dict(s=s, cfg=cfg, disc=disc, pparams=pparams, dparams=dparams, mf=mf, apply=apply)


def test_it_is_the_policy_with_a_binary_head(setup):
  s, cfg, d = setup["s"], setup["cfg"], setup["dparams"]
  assert set(d) == {"agent_decoder", "score_head"}
  assert set(setup["pparams"]["agent_decoder"]) - set(d["agent_decoder"]) == {"token_head", "value_head"}
  out = setup["apply"](d, setup["mf"], s.agents)
  pol = jax.jit(lambda p, m, a: s.model.apply({"params": p}, m, a, method=SmartPolicy.forward))(
      setup["pparams"], setup["mf"], s.agents)
  # D's logit = the new head on the policy's last agent-agent features (its graph = the policy's here).
  head = MLPLayer(cfg.mlp_width, 1).apply({"params": d["score_head"]}, pol.agent[-1])[..., 0]
  valid = np.asarray(s.agents.valid)
  np.testing.assert_allclose(np.asarray(out.scene_logit)[valid], np.asarray(head)[valid], rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(out.embedding), np.asarray(pol.embedding))
  np.testing.assert_array_equal(np.asarray(out.pairs.idx), np.asarray(pol.graph.a2a_idx))


def test_output_shapes_and_masking(setup):
  s, d = setup["s"], setup["dparams"]
  A, T = s.agents.valid.shape
  holes = np.asarray(s.agents.valid).copy()
  holes[1, 5:9] = holes[2, :3] = False  # an agent that drops out for 2 s, one that appears late
  agents = s.agents.replace(valid=jnp.asarray(holes))
  out = setup["apply"](d, setup["mf"], agents)
  assert out.scene_logit.shape == (A, T) and out.inter_logit is None
  assert out.pairs.idx.shape == out.pairs.mask.shape == (A, T, s.cfg.k_agent_agent)
  assert out.embedding.shape == (A, T, s.cfg.hidden_dim)
  valid = holes
  assert not valid[5].any() and valid[:5].any()  # agent 5 is padding
  logit = np.asarray(out.scene_logit)
  assert np.all(logit[~valid] == 0.0) and np.all(logit[valid] != 0.0)
  # Whatever sits in invalid nodes (the padded agent, invalid steps) changes no valid logit.
  rng = np.random.default_rng(3)
  junk = lambda a, scale: jnp.where(jnp.asarray(~valid).reshape(valid.shape + (1,) * (a.ndim - 2)),
                                    jnp.asarray(rng.normal(0, scale, a.shape), a.dtype), a)
  noisy = agents.replace(pos=junk(agents.pos, 30.0), heading=junk(agents.heading, 3.0),
                         token_box=junk(agents.token_box, 5.0))
  out2 = setup["apply"](d, setup["mf"], noisy)
  np.testing.assert_allclose(np.asarray(out2.scene_logit), logit, rtol=1e-5, atol=1e-6)
  # and the neighbour mask never points at an invalid agent
  steps = np.arange(T)[None, :, None]
  m, idx = np.asarray(out.pairs.mask), np.asarray(out.pairs.idx)
  assert m.any() and valid[idx, steps][m].all() and valid[:, :, None].repeat(m.shape[-1], -1)[m].all()


def test_pose_gradients_are_finite_for_a_standing_agent(setup):
  # Gradient penalties differentiate D w.r.t. poses; an agent that does not move (zero motion,
  # coincident temporal edges) must not give NaN derivatives.
  s, d = setup["s"], setup["dparams"]
  pos = s.agents.pos.at[0].set(s.agents.pos[0, :1])
  agents = s.agents.replace(pos=pos)
  valid = agents.valid

  def total(p, h, params):  # params as an argument: numpy leaves would be indexed by tracers
    out = setup["disc"].apply({"params": params}, setup["mf"], agents.replace(pos=p, heading=h))
    return jnp.sum(jnp.where(valid, out.scene_logit, 0.0))

  gp, gh = jax.jit(jax.grad(total, (0, 1)))(agents.pos, agents.heading, d)
  assert np.isfinite(np.asarray(gp)).all() and np.isfinite(np.asarray(gh)).all()
  assert np.abs(np.asarray(gp)[0]).sum() > 0  # the standing agent's pose does matter


def test_init_from_policy_rejects_another_model(setup):
  s = setup["s"]
  other = dataclasses.replace(s.cfg, hidden_dim=32, head_dim=8)
  disc = dl.make_discriminator(setup["cfg"], other)
  mf = setup["mf"].replace(feat=jnp.zeros(setup["mf"].feat.shape[:1] + (32,), jnp.float32))
  with pytest.raises(ValueError, match=r"policy parameter agent_decoder\['.*'\].* has shape"):
    pd.init_from_policy(dl.init_params(disc, 0, mf, s.agents), setup["pparams"])
  with pytest.raises(ValueError, match="needs the policy's ModelConfig"):
    dl.make_discriminator(setup["cfg"])
  with pytest.raises(ValueError, match="disc.backbone='policy' needs disc.kind='ps_gail'"):
    dl.DiscConfig(kind="decomposed", backbone="policy")
  with pytest.raises(ValueError, match="disc.backbone='shared' is not one of"):
    dl.DiscConfig(kind="ps_gail", backbone="shared")


def _ps_config(world, *variants, overrides=()):
  return load_config(os.path.join(ROOT, f"configs/ps_gail.py:{world['root']},tiny,{','.join(variants)}"),
                     list(overrides))


def test_old_configs_and_stage_sharing(world):
  sep = gail.GailSpec.from_config(_ps_config(world, "k5"))
  pol = gail.GailSpec.from_config(_ps_config(world, "k5", "policy_backbone"))
  # A config saved before disc.backbone existed reads as the separate network.
  old = {k: v for k, v in _ps_config(world, "k5").disc.to_dict().items() if k != "backbone"}
  assert dl.DiscConfig.from_config(old) == sep.disc and sep.disc.backbone == "separate"
  (c0, d0, p0), (c1, d1, p1) = gail.stage_specs(sep), gail.stage_specs(pol)
  assert c0 == c1 and p0 == p1 and d0 != d1  # the rollout and policy update compile once for both
  assert d1.model == pol.model  # the policy-backbone discriminator stage is built from config.model


@pytest.mark.slow
def test_backbone_starts_from_bc_and_one_iteration_trains_it(world):
  config = _ps_config(world, "policy_backbone")
  spec = gail.GailSpec.from_config(config)
  assert spec.disc.backbone == "policy" and spec.disc.kind == "ps_gail"
  mesh = mesh_lib.make_mesh(jax.devices()[:1])
  table = jax.device_put(agent_tok.vocab_table(world["vocab"]), mesh_lib.replicated(mesh))
  state, _ = gail.initial_state(config, spec, world["bc"], table, world["vocab"].content_hash, mesh)
  before = jax.device_get(state)  # the iteration donates the state's buffers
  bc = world["params"]["agent_decoder"]
  flat = lambda t: {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(t)[0]}
  bb, bc_flat = flat(before.disc_params["agent_decoder"]), flat(bc)
  assert bb and set(bb) <= set(bc_flat)
  for k, x in bb.items():
    np.testing.assert_array_equal(x, bc_flat[k], err_msg=k)
  head = flat(before.disc_params["score_head"])
  assert head and any(np.abs(x).sum() > 0 for x in head.values())  # the new head, freshly drawn

  batch = next(iter(SceneLoader(config.gail.train_cache, int(config.gail.global_batch), seed=int(config.gail.seed),
                                device_put=False, read_threads=1, device_prefetch=0)))
  fn = gail.make_iteration_fn(spec, mesh, True)
  after, m = jax.device_get(fn(state, mesh_lib.shard_batch(batch, mesh), table))
  assert int(after.step) == 1 and np.isfinite(m["disc/loss"]) and 0.0 < m["disc/policy_score_mean"] < 1.0
  moved = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  assert moved(after.disc_params["agent_decoder"], before.disc_params["agent_decoder"])
  assert moved(after.disc_params["score_head"], before.disc_params["score_head"])
  # The policy trains on its own copy: its frozen map encoder stays, its decoder moves apart from D's.
  assert not moved(after.policy_params["map_encoder"], before.policy_params["map_encoder"])
  assert moved(after.policy_params["agent_decoder"], bc)

