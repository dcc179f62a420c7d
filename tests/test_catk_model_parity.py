"""Model parity with CAT-K's SMART (NVlabs/catk @ d238867): CAT-K's weights converted by
`models.catk_weights` give CAT-K's numbers in our model.

The reference is tests/fixtures/catk/catk_parity.npz (tools/catk_fixtures.py; README beside it):
CAT-K's SMART-nano with a random state dict rebuilt here from numpy (`random_state_dict`), run in
eval mode on one synthetic scenario with our arc map templates, its exact inputs stored. Our policy
takes the same inputs (`model.map_tokens = "templates"`, `motion_feature = "catk"`, edge embeddings
evaluated exactly) and must give CAT-K's map features after every layer, node embeddings, block-0
outputs and logits within 1e-4 relative. Random-weight logits barely depend on the input, so the
intermediate stages carry most of the evidence.
"""
import json

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import catk_fixture
from decompgail_jax.models import catk_weights as cw
from decompgail_jax.models import policy as pol
from decompgail_jax.models.agent_decoder import AgentInputs, _motion
from decompgail_jax.models.graph import rel_pose
from decompgail_jax.tokens import agent as ta
from decompgail_jax.tokens.map import MapTokens, piece_shape, template_index
from decompgail_jax.tokens.map_templates import arc_templates
from decompgail_jax.tokens.vocab import load_vocab

RTOL = 1e-4


def assert_close(actual, desired, what):
  """Within RTOL of each value, plus RTOL of the reference's RMS (values near zero)."""
  desired = np.asarray(desired, np.float64)
  atol = RTOL * float(np.sqrt(np.mean(desired ** 2)))
  np.testing.assert_allclose(np.asarray(actual, np.float64), desired, rtol=RTOL, atol=atol, err_msg=what)


@pytest.fixture(scope="module")
def ref():
  return catk_fixture.load()


@pytest.fixture(scope="module")
def state_dict(ref):
  return catk_fixture.tool().random_state_dict(json.loads(str(ref["model_param_shapes"])), int(ref["model_seed"]))


@pytest.fixture(scope="module")
def cfg(ref):
  return cw.catk_model_config(json.loads(str(ref["model_config"])), rel_table_points=0)


@pytest.fixture(scope="module")
def inputs(ref):
  M = ref["model_in_map_position"].shape[0]
  mt = MapTokens(pos=jnp.asarray(ref["model_in_map_position"]), theta=jnp.asarray(ref["model_in_map_orientation"]),
                 shape=jnp.asarray(arc_templates()[ref["model_in_map_token_idx"]].reshape(M, 22)),
                 point_type=jnp.asarray(ref["model_in_map_type"], jnp.int32),
                 pl_type=jnp.asarray(ref["model_in_map_pl_type"], jnp.int32),
                 light=jnp.asarray(ref["model_in_map_light_type"], jnp.int32), mask=jnp.ones(M, bool))
  table = ta.vocab_table(load_vocab("package:vocab_synthetic.npz"))  # the vocabulary CAT-K ran with
  atype = jnp.asarray(ref["model_in_agent_type"], jnp.int32)
  idx = jnp.asarray(ref["model_in_agent_sampled_idx"], jnp.int32)
  agents = AgentInputs(pos=jnp.asarray(ref["model_in_agent_sampled_pos"]),
                       heading=jnp.asarray(ref["model_in_agent_sampled_heading"]),
                       valid=jnp.asarray(ref["model_in_agent_valid_mask"]),
                       token_box=ta.token_box_features(table, jnp.broadcast_to(atype[:, None], idx.shape), idx),
                       agent_type=atype, shape=jnp.asarray(ref["model_in_agent_shape"]))
  return mt, agents


@pytest.fixture(scope="module")
def outputs(cfg, inputs, state_dict):
  mt, agents = inputs
  model = pol.SmartPolicy(cfg)
  params = cw.convert_state_dict(state_dict, cfg, pol.fast_init(model, 0, mt, agents)["params"])

  def run(p, m, a):
    mf, st = model.apply({"params": p}, m, method=pol.SmartPolicy.encode_map, capture_intermediates=True)
    return mf, st["intermediates"]["map_encoder"], model.apply({"params": p}, mf, a, method=pol.SmartPolicy.forward)
  return jax.jit(run)(params, mt, agents)


def test_template_index_matches_catk(ref):
  shape = piece_shape(jnp.asarray(ref["map_traj_pos"], jnp.float32), jnp.asarray(ref["map_traj_theta"], jnp.float32))
  idx = np.asarray(template_index(shape, jnp.asarray(arc_templates())))
  np.testing.assert_array_equal(idx, ref["model_in_map_token_idx"])


def test_neighbour_caps_do_not_bind(ref, cfg):
  """Our top-k graphs select CAT-K's radius-graph neighbours only where no cap binds: check on this scene."""
  mp = ref["model_in_map_position"].astype(np.float64)
  ap, av = ref["model_in_agent_sampled_pos"].astype(np.float64), ref["model_in_agent_valid_mask"]
  map_map = (np.linalg.norm(mp[:, None] - mp[None], axis=-1) <= cfg.pl2pl_radius).sum(1) - 1
  map_agent = (np.linalg.norm(ap[:, :, None] - mp[None, None], axis=-1) <= cfg.pl2a_radius).sum(-1)[av]
  d_aa = np.linalg.norm(ap[:, None] - ap[None], axis=-1)  # [A, A, T]
  agent_agent = ((d_aa <= cfg.a2a_radius) & av[:, None] & av[None]).sum(1) - 1
  assert map_map.max() <= cfg.k_map_map and map_agent.max() <= cfg.k_map_agent
  assert agent_agent[av].max() <= cfg.k_agent_agent
  assert map_agent.max() > cfg.k_map_map  # the map->agent cap is the one that could matter


def test_map_encoder_matches_catk(ref, outputs):
  mf, inter, _ = outputs
  rows = ref["model_map_rows"]
  x_in = sum(np.asarray(inter[n]["__call__"][0]) for n in ("shape_emb", "point_type_emb", "pl_type_emb", "light_emb"))
  assert_close(x_in[rows], ref["model_map_in"], "map token embedding")
  for l in range(2):
    assert_close(np.asarray(inter[f"map_attn_{l}"]["__call__"][0])[rows], ref[f"model_map_layer{l}"], f"map layer {l}")
  assert_close(np.asarray(mf.feat)[rows], ref["model_map_feature"], "map features")


def test_decoder_stages_and_logits_match_catk(ref, inputs, outputs):
  _, agents = inputs
  _, _, out = outputs
  rows = ref["model_agent_rows"]
  valid = np.asarray(agents.valid)[rows]  # invalid nodes: CAT-K zeroes their poses; nothing reads them
  for name, ours in (("emb", out.embedding), ("t0", out.temp[0]), ("m0", out.map[0]), ("a0", out.agent[0])):
    assert_close(np.asarray(ours)[rows][valid], ref[f"model_agent_{name}"][valid], f"decoder stage {name}")
  logits = np.asarray(out.logits)[:, 1:17]  # CAT-K returns positions 1 .. 16 (actions 10->15 .. 85->90)
  v = ref["model_logits_valid"]
  assert_close(logits[..., ref["model_logit_columns"]][v], ref["model_logits"][v], "logits")
  lse = jax.nn.logsumexp(jnp.asarray(logits, jnp.float64) if jax.config.jax_enable_x64 else logits, -1)
  assert_close(np.asarray(lse)[v], ref["model_logits_logsumexp"][v], "logsumexp over 2048")
  np.testing.assert_array_equal(logits.argmax(-1)[v], ref["model_logits_argmax"][v])


def test_converter_names_what_does_not_fit(state_dict, cfg, inputs):
  mt, agents = inputs
  fresh = pol.fast_init(pol.SmartPolicy(cfg), 0, mt, agents)["params"]
  sd = dict(state_dict)
  key = "agent_encoder.t_attn_layers.2.to_v.bias"
  with pytest.raises(cw.CatkWeightError, match=key.replace(".", r"\.") + " missing"):
    cw.convert_state_dict({k: v for k, v in sd.items() if k != key}, cfg, fresh)
  with pytest.raises(cw.CatkWeightError, match="no home.*extra.weight"):
    cw.convert_state_dict({**sd, "extra.weight": np.zeros(3, np.float32)}, cfg, fresh)
  bad = {**sd, "map_encoder.token_emb.mlp.0.weight": np.zeros((128, 6), np.float32)}
  with pytest.raises(cw.CatkWeightError, match=r"map_encoder\.token_emb\.mlp\.0\.weight has shape \(128, 6\)"):
    cw.convert_state_dict(bad, cfg, fresh)
  twin = "map_encoder.pt2pt_layers.0.attn_prenorm_x_src.weight"
  with pytest.raises(cw.CatkWeightError, match="shares one LayerNorm"):
    cw.convert_state_dict({**sd, twin: sd[twin] + 1.0}, cfg, fresh)
  # Lightning's "encoder." prefix is accepted; our value head (no CAT-K counterpart) keeps fresh values
  got = cw.convert_state_dict({f"encoder.{k}": v for k, v in sd.items()}, cfg, fresh)
  flat = flax.traverse_util.flatten_dict(got)
  fr = flax.traverse_util.flatten_dict(fresh)
  heads = [k for k in flat if k[:2] == cw.OURS_ONLY]
  assert heads and all(np.array_equal(flat[k], fr[k]) for k in heads)
  np.testing.assert_array_equal(flat[("agent_decoder", "type_emb", "embedding")], sd["agent_encoder.type_a_emb.weight"])


def test_catk_config_translation(ref):
  c = cw.catk_model_config(json.loads(str(ref["model_config"])))
  assert (c.hidden_dim, c.num_heads, c.head_dim, c.num_map_layers, c.num_agent_layers) == (64, 4, 8, 2, 4)
  assert (c.pl2pl_radius, c.pl2a_radius, c.a2a_radius, c.time_window) == (10.0, 20.0, 20.0, 4)
  assert (c.map_tokens, c.motion_feature) == ("templates", "catk")
  with pytest.raises(cw.CatkWeightError, match="lacks hidden_dim"):
    cw.catk_model_config({"num_heads": 4})


def test_motion_feature_forms():
  """CAT-K's quirk P1: an invalid previous pose counts as the global origin; ours masks it to zero."""
  pos = jnp.asarray([[300.0, 400.0], [3.0, 4.0]])
  prev = jnp.asarray([[1.0, 2.0], [0.0, 0.0]])
  head = jnp.asarray([0.0, 0.0])
  prev_valid, valid = jnp.asarray([False, True]), jnp.asarray([True, True])
  np.testing.assert_allclose(_motion(pos, head, prev, prev_valid, valid, "masked"), [[0.0, 0.0], [5.0, np.arctan2(4, 3)]],
                             rtol=1e-6)
  np.testing.assert_allclose(_motion(pos, head, prev, prev_valid, valid, "catk"),
                             [[500.0, np.arctan2(400, 300)], [5.0, np.arctan2(4, 3)]], rtol=1e-6)


def test_zero_offset_angle_is_zero_in_every_quadrant():
  """A standing agent's motion / temporal edge has a zero offset: its angle must not depend on the
  heading (atan2 of signed zeros gave pi for headings in (-pi, -pi/2))."""
  head = jnp.asarray([0.3, 2.0, -2.0, -0.5, np.pi, -np.pi / 2 - 0.1])
  p = jnp.broadcast_to(jnp.asarray([1234.5, -987.25]), (6, 2))
  np.testing.assert_array_equal(np.asarray(rel_pose(p, head, p, head))[:, :2], 0.0)


def test_rollout_replay_matches_catk_inference(ref, cfg, inputs, state_dict):
  """CAT-K's closed-loop `inference` (the token nearest the log among all 2048 each step), replayed
  through our incremental `step` with its chosen tokens, poses and validity: the same logits at every
  one of the 16 steps, and our token -> pose update gives CAT-K's poses (float32 at ~5 km: 1 mm)."""
  mt, agents = inputs
  table = ta.vocab_table(load_vocab("package:vocab_synthetic.npz"))
  atype = agents.agent_type
  idx, pos, head, valid = (jnp.asarray(ref[f"model_roll_{k}"]) for k in ("idx", "pos", "head", "valid"))
  hist = AgentInputs(pos=pos[:, :2], heading=head[:, :2], valid=valid[:, :2], agent_type=atype, shape=agents.shape,
                     token_box=ta.token_box_features(table, jnp.broadcast_to(atype[:, None], (atype.shape[0], 2)),
                                                     idx[:, :2]))
  model = pol.SmartPolicy(cfg)
  params = cw.convert_state_dict(state_dict, cfg, pol.fast_init(model, 0, mt, agents)["params"])

  @jax.jit
  def replay(p, m):
    mf = model.apply({"params": p}, m, method=pol.SmartPolicy.encode_map)
    out = model.apply({"params": p}, mf, hist, method=pol.SmartPolicy.forward)

    def body(cache, t):
      new = pol.step_inputs(table, atype, idx[:, t], pos[:, t], head[:, t], valid[:, t])
      o, cache = model.apply({"params": p}, mf, cache, new, method=pol.SmartPolicy.step)
      return cache, o.logits
    _, later = jax.lax.scan(body, pol.cache_from_output(cfg, out, hist), jnp.arange(2, 17))
    return jnp.concatenate([out.logits[:, 1][None], later], 0).transpose(1, 0, 2)  # [A, 16, V]

  logits = np.asarray(replay(params, mt))
  v = ref["model_roll_valid"][:, 1:-1]
  assert len(np.unique(ref["model_roll_idx"][:, 2:])) > 100  # a real rollout, not one repeated token
  assert_close(logits[..., ref["model_logit_columns"]][v], ref["model_roll_logits"][v], "rollout logits")
  assert_close(np.asarray(jax.nn.logsumexp(logits, -1))[v], ref["model_roll_logsumexp"][v], "rollout logsumexp")
  # the next pose: the chosen token's end pose placed at the current pose
  end = np.asarray(table.traj)[np.asarray(atype)[:, None], ref["model_roll_idx"][:, 2:], -1]  # [A, 16, 3]
  prev, h = ref["model_roll_pos"][:, 1:-1].astype(np.float64), ref["model_roll_head"][:, 1:-1].astype(np.float64)
  c, s = np.cos(h), np.sin(h)
  nxt = prev + np.stack([c * end[..., 0] - s * end[..., 1], s * end[..., 0] + c * end[..., 1]], -1)
  np.testing.assert_allclose(nxt, ref["model_roll_pos"][:, 2:], atol=1e-3)
  np.testing.assert_allclose(np.angle(np.exp(1j * (h + end[..., 2] - ref["model_roll_head"][:, 2:]))), 0.0, atol=1e-3)
