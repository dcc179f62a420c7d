"""The rollout engine: cache == recompute, batch independence, sharding, masking, log replay, output layout.

One small policy (nano preset cut to 2 agent layers, 1 map layer, 8 Fourier bands, V = 64) and one
batch of 8 scenes (8 agent slots, 6 real agents, 32 map tokens), compiled once per mode and shared.
Scene 5 has tracks that end mid-future (one mid-token), a gap and a late start, far from (0, 0).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.data.loader import data_mesh, stack_scenes
from decompgail_jax.data.scene import CURRENT_INDEX, Scene, dummy_scene
from decompgail_jax.models import testing as fixtures
from decompgail_jax.models.policy import AgentInputs, SmartPolicy, agent_inputs
from decompgail_jax.sim import sampling
from decompgail_jax.sim.config import RolloutConfig
from decompgail_jax.sim.output import rollout_arrays
from decompgail_jax.sim.rollout import make_rollout_fn, scene_keys
from decompgail_jax.submission import validate_rollouts
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok
from decompgail_jax.xla_options import FAST_COMPILE

S, A, M, R, V = 8, 8, 32, 4, 64
FAST = FAST_COMPILE  # faster XLA compiles for tests
HIDDEN = 5      # scenes 1 and 2: agent 5 is real but invalid at the current step
GAP = (4, 2)    # scene 4, agent 2: a gap at steps 40..52 (filled by the tokenizer: every log token valid)
ENDING = 5      # scene 5: smooth tracks far from the origin; first invalid step of the tracks that end:
ENDS = {0: 63, 1: 33, 2: 71, 4: 86}
ENDING_GAP = (2, 40, 44)  # agent 2 also has a gap at steps 40..43
LATE = (3, 7)   # agent 3 is first seen at step 7
OFFSET = np.array([3000.0, -1200.0])


def _scene(seed: int, index: int) -> dict:
  rng = np.random.default_rng(seed)
  d = dummy_scene(rng, A, M, num_real_agents=6).to_dict()
  d = {k: np.array(v) for k, v in d.items()}
  d["agent_type"][:6] = [0, 1, 2, 0, 0, 1]
  d["agent_xyz"][:6, :, 2] = rng.uniform(-2, 2, (6, 1)) + 0.01 * np.arange(91)  # z moves: step 10 matters
  d["scenario_index"] = np.int32(index)
  return d


def _ending_scene(index: int) -> dict:
  """Smooth per-type motion (vehicle, pedestrian and cyclist speeds the kinematic vocabulary covers),
  constant z, every real agent evaluated, a road-edge loop (for the metrics), invalid steps stored as
  WOMD stores them: (0, 0, 0)."""
  d = _scene(21, index)
  rng = np.random.default_rng(22)
  d["agent_type"][:6] = [0, 0, 0, 0, 1, 2]
  speed = np.array([10.0, 8.0, 12.0, 6.0, 1.5, 5.0])
  yaw = np.array([0.05, -0.08, 0.0, 0.1, 0.0, -0.05])
  head = rng.uniform(-np.pi, np.pi, (6, 1)) + yaw[:, None] * np.arange(91) * 0.1
  step = speed[:, None, None] * 0.1 * np.stack([np.cos(head), np.sin(head)], -1)
  d["agent_xyz"][:6, :, :2] = OFFSET + rng.uniform(-30, 30, (6, 1, 2)) + np.cumsum(step, 1)
  d["agent_xyz"][:6, :, 2] = 0.5
  d["agent_heading"][:6] = head
  d["agent_vel"][:6] = step / 0.1
  d["map_pos"] += OFFSET
  valid = d["agent_valid"]
  for a, end in ENDS.items():
    valid[a, end:] = False
  valid[ENDING_GAP[0], ENDING_GAP[1]:ENDING_GAP[2]] = False
  valid[LATE[0], :LATE[1]] = False
  d["agent_xyz"][~valid] = 0.0
  d["agent_heading"][~valid] = 0.0
  d["agent_vel"][~valid] = 0.0
  d["agent_eval"][:6] = True
  corners = OFFSET + np.array([[-300.0, -300.0], [300.0, -300.0], [300.0, 300.0], [-300.0, 300.0], [-300.0, -300.0]])
  E = d["edge_poly"].shape[0]
  t = np.linspace(0.0, 4.0, E)
  k = np.minimum(t.astype(int), 3)
  d["edge_xyz"][:, :2] = corners[k] + (t - k)[:, None] * (corners[k + 1] - corners[k])
  d["edge_poly"][:] = 0
  return d


def _batch(others_seed: int = 0) -> Scene:
  base = _scene(1, 100)
  hidden1 = {k: v.copy() for k, v in base.items()}
  hidden1["agent_valid"][HIDDEN, CURRENT_INDEX:] = False
  hidden2 = {k: v.copy() for k, v in hidden1.items()}
  hidden2["agent_xyz"][HIDDEN, :, :2] += 7.0  # same (hidden) agent, different log: nobody may notice
  hidden2["agent_heading"][HIDDEN] += 1.0
  gap = _scene(5, 104)
  gap["agent_valid"][GAP[1], 40:53] = False
  scenes = [base, hidden1, hidden2, _scene(4 + 10 * others_seed, 103), gap]
  scenes += [_ending_scene(105)] + [_scene(7 + i + 10 * others_seed, 106 + i) for i in range(S - 6)]
  return stack_scenes([Scene.from_dict(s) for s in scenes])


@pytest.fixture(scope="module")
def setup():
  table = fixtures.kinematic_table(V, seed=3)
  mcfg = fixtures.model_cfg("nano", vocab_size=V, num_agent_layers=2, num_map_layers=1, num_freq_bands=8)
  scenes = _batch()
  model, params = fixtures.init_policy(mcfg, table, jax.tree.map(lambda a: a[0], scenes), seed=0)
  cfg = RolloutConfig(num_rollouts=R, top_k=8, return_logits=True)
  run = make_rollout_fn(model, cfg, compiler_options=FAST)
  keys = scene_keys(jax.random.key(7), scenes.scenario_index)
  out = run(params, scenes, keys, table)

  @functools.partial(jax.jit, compiler_options=FAST)
  def forward(params, scene, inp):  # teacher-forced forward of one scene over R input sequences
    mf = model.apply({"params": params}, map_tok.map_tokens(scene), method=SmartPolicy.encode_map)
    return jax.vmap(lambda i: model.apply({"params": params}, mf, i, method=SmartPolicy.forward))(inp)

  return dict(table=table, model=model, params=params, scenes=scenes, cfg=cfg, run=run, keys=keys, out=out,
              forward=forward)


def _scene_at(scenes, s):
  return jax.tree.map(lambda a: a[s], scenes)


def _pick(out, s):
  return jax.tree.map(lambda a: np.asarray(a[s]), out)


def test_output_shapes(setup):
  out = setup["out"]
  assert out.idx.shape == (S, R, A, 18) and out.pos.shape == (S, R, A, 18, 2)
  assert out.x.shape == out.z.shape == out.heading_10hz.shape == (S, R, A, 80)
  assert out.log_prob.shape == out.value.shape == (S, R, A, 16)
  assert out.logits.shape == (S, R, A, 16, V)
  # rollouts differ from one another (sampling with R independent keys), and top-8 is respected
  idx = np.asarray(out.idx[0, :, :6, 2:])
  assert (idx != idx[:1]).any()
  lp = np.asarray(out.log_prob)[np.asarray(out.valid[..., 2:])]
  assert np.isfinite(lp).all() and (lp <= 0).all()


def test_cached_equals_recomputed_logits(setup):
  """Every decision's logits (incremental, per-layer caches) == a teacher-forced forward over the rollout."""
  out, table = setup["out"], setup["table"]
  for s in (0, 1, 4):
    o = _pick(out, s)
    scene = _scene_at(setup["scenes"], s)
    atype = agent_tok.tokenize_scene(scene, table).agent_type
    t = np.broadcast_to(np.asarray(atype)[None, :, None], o.idx.shape)
    inp = AgentInputs(pos=o.pos, heading=o.heading, valid=o.valid,
                      token_box=agent_tok.token_box_features(table, t, o.idx),
                      agent_type=jnp.broadcast_to(atype, (R, A)), shape=jnp.broadcast_to(scene.agent_shape, (R, A, 3)))
    fwd = setup["forward"](setup["params"], scene, inp)
    sim = o.agent_valid
    np.testing.assert_allclose(o.logits[:, sim], np.asarray(fwd.logits)[:, sim, 1:17], rtol=1e-4, atol=1e-4)
    ok = o.valid[..., 2:]
    np.testing.assert_allclose(o.value[ok], np.asarray(fwd.value)[:, :, 1:17][ok], rtol=1e-4, atol=1e-4)
    lp = np.asarray(sampling.log_prob(fwd.logits[:, :, 1:17], jnp.asarray(o.idx[..., 2:]), setup["cfg"]))
    np.testing.assert_allclose(o.log_prob[ok], lp[ok], rtol=1e-4, atol=1e-4)


def test_scene_independent_of_batch(setup):
  """Scene 0 (same key) gives bit-identical rollouts when every other scene of the batch changes."""
  other = _batch(others_seed=1)
  out2 = setup["run"](setup["params"], other, setup["keys"], setup["table"])
  a, b = _pick(setup["out"], 0), _pick(out2, 0)
  assert not np.array_equal(np.asarray(out2.x[3]), np.asarray(setup["out"].x[3]))  # the others did change
  for f in dataclasses.fields(a):
    np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


def test_same_key_same_rollouts_on_8_devices(setup):
  assert jax.device_count() == 8
  mesh = data_mesh()
  run8 = make_rollout_fn(setup["model"], setup["cfg"], mesh, compiler_options=FAST)
  out8 = run8(setup["params"], setup["scenes"], setup["keys"], setup["table"])
  assert len(out8.x.sharding.device_set) == 8
  out1 = setup["out"]
  np.testing.assert_array_equal(np.asarray(out8.idx), np.asarray(out1.idx))
  for name in ("x", "y", "z", "heading_10hz", "log_prob", "value"):
    np.testing.assert_allclose(np.asarray(getattr(out8, name)), np.asarray(getattr(out1, name)), rtol=1e-5, atol=1e-5)
  again = setup["run"](setup["params"], setup["scenes"], setup["keys"], setup["table"])
  np.testing.assert_array_equal(np.asarray(again.x), np.asarray(out1.x))  # deterministic given the key


def test_invalid_agents_never_move_and_are_not_written(setup):
  out, scenes = setup["out"], setup["scenes"]
  for s in (1, 2):
    o = _pick(out, s)
    assert not o.agent_valid[HIDDEN] and o.agent_valid[:6].sum() == 5 and not o.agent_valid[6:].any()
    xy10 = np.asarray(scenes.agent_xyz[s, HIDDEN, CURRENT_INDEX, :2])
    np.testing.assert_array_equal(o.x[:, HIDDEN], np.full((R, 80), xy10[0], np.float32))
    np.testing.assert_array_equal(o.y[:, HIDDEN], np.full((R, 80), xy10[1], np.float32))
    assert (o.idx[:, HIDDEN] == 0).all() and not o.valid[:, HIDDEN].any()
    assert (o.log_prob[:, HIDDEN] == 0).all() and (o.value[:, HIDDEN] == 0).all()
    for a in range(6, A):  # padding slots stay at the origin
      assert (o.x[:, a] == 0).all() and (o.y[:, a] == 0).all()
  # the hidden agent's (different) logs in scenes 1 and 2 change nothing for the others (same key)
  a, b = _pick(out, 1), _pick(out, 2)
  others = [i for i in range(A) if i != HIDDEN]
  for name in ("idx", "x", "y", "heading_10hz", "log_prob", "value"):
    np.testing.assert_array_equal(getattr(a, name)[:, others], getattr(b, name)[:, others], err_msg=name)
  d = rollout_arrays(out, scenes, [f"s{i}" for i in range(S)])
  assert (d["object_id"][1, HIDDEN] == -1) and (d["x"][1, :, HIDDEN] == 0).all()


def test_z_held_at_current_step(setup):
  out, scenes = setup["out"], setup["scenes"]
  z10 = np.asarray(scenes.agent_xyz[:, :, CURRENT_INDEX, 2])  # [S, A]
  sim = np.asarray(out.agent_valid)
  z = np.asarray(out.z)  # [S, R, A, 80]
  want = np.broadcast_to(z10[:, None, :, None], z.shape)
  np.testing.assert_array_equal(z[np.broadcast_to(sim[:, None, :, None], z.shape)],
                                want[np.broadcast_to(sim[:, None, :, None], z.shape)])
  assert np.abs(z10[0, :6] - np.asarray(scenes.agent_xyz[0, :6, 0, 2])).min() > 0.09  # not the first step's z


def test_npz_layout_passes_submission_validation(setup):
  out, scenes = setup["out"], setup["scenes"]
  ids = [f"scn{i}" for i in range(S)]
  d = rollout_arrays(out, scenes, ids)
  assert d["x"].dtype == np.float32 and d["object_id"].dtype == np.int64 and d["x"].shape == (S, R, A, 80)
  sim = np.asarray(out.agent_valid)
  want = {sid: np.asarray(scenes.agent_id[i])[sim[i]].astype(np.int64) for i, sid in enumerate(ids)}
  validate_rollouts(d, want, n_rollouts=R)
  assert all(len(want[s]) == (5 if i in (1, 2) else 6) for i, s in enumerate(ids))
  keep = np.arange(S) < 3
  assert rollout_arrays(out, scenes, ids, keep)["x"].shape[0] == 3


@pytest.fixture(scope="module")
def replay(setup):
  """Log replay (teacher-forced, R = 2) of the batch."""
  cfg = dataclasses.replace(setup["cfg"], teacher_forced=True, num_rollouts=2, return_logits=False)
  run = make_rollout_fn(setup["model"], cfg, compiler_options=FAST)
  return dict(cfg=cfg, out=run(setup["params"], setup["scenes"], setup["keys"], setup["table"]))


def test_log_replay_reproduces_tokenized_log(setup, replay):
  table, scenes, cfg, out = setup["table"], setup["scenes"], replay["cfg"], replay["out"]
  for s in (0, 3, 4, ENDING):
    scene = _scene_at(scenes, s)
    tok = jax.tree.map(np.asarray, agent_tok.tokenize_scene(scene, table))
    o = _pick(out, s)
    ok = tok.valid & o.agent_valid[:, None]
    if s == 4:
      assert tok.valid[GAP[1]].all()  # the gap is filled before tokenizing
    if s == ENDING:  # tokens are invalid exactly after the end (token k ends at step 5(k+1))
      for a, end in ENDS.items():
        np.testing.assert_array_equal(tok.valid[a, 2:], 5 * np.arange(3, 19) < end, err_msg=str(a))
      assert tok.valid[LATE[0], 1:].all() and not tok.valid[LATE[0], 0]  # back-extrapolated to step 5
    for r in range(2):
      np.testing.assert_array_equal(o.idx[r][ok], tok.idx[ok])
      np.testing.assert_allclose(o.pos[r][ok], tok.pos[ok], rtol=0, atol=1e-4)
      np.testing.assert_allclose(o.heading[r][ok], tok.heading[ok], rtol=0, atol=1e-5)
      np.testing.assert_array_equal(o.valid[r], ok)
      # the 10 Hz poses at every token end are the tokenized log's poses
      end = 5 * np.arange(1, 17) - 1
      np.testing.assert_allclose(o.x[r][:, end][ok[:, 2:]], tok.pos[:, 2:, 0][ok[:, 2:]], atol=1e-4)
    # log-probs are the teacher-forced (BC) forward's log-likelihood of the log tokens
    inp = agent_inputs(agent_tok.tokenize_scene(scene, table), table, scene.agent_shape)
    inp = jax.tree.map(lambda a: jnp.broadcast_to(a, (R,) + a.shape), inp)  # R: reuses the compiled forward
    fwd = setup["forward"](setup["params"], scene, inp)
    lp = np.asarray(sampling.log_prob(fwd.logits[0, :, 1:17], jnp.asarray(tok.idx[:, 2:]), cfg))
    np.testing.assert_allclose(o.log_prob[0][ok[:, 2:]], lp[ok[:, 2:]], rtol=1e-4, atol=1e-4)


def _ending_log():
  """The ending scene's raw log (xy [A, 91, 2], valid [A, 91]) and its real agents."""
  d = _ending_scene(105)
  return d["agent_xyz"][..., :2], d["agent_valid"] & d["agent_mask"][:, None], np.flatnonzero(d["agent_mask"])


def test_log_replay_of_ending_tracks_follows_the_stored_log(replay):
  o = _pick(replay["out"], ENDING)
  xy, valid, real = _ending_log()
  out = np.stack([o.x, o.y], -1)  # [R, A, 80, 2], steps 11..90
  assert o.agent_valid[real].all()
  for a in real:
    last = np.flatnonzero(valid[a])[-1]
    fut_ok = valid[a, 11:]
    err = np.linalg.norm(out[:, a] - xy[None, a, 11:], axis=-1)  # [R, 80]
    # at every valid log step the 10 Hz output is the log within the tokenization error (V = 64) ...
    assert err[:, fut_ok].max() < 0.6, (a, err[:, fut_ok].max())
    # ... and once the log has ended its 10 Hz output is the log as stored (WOSAC's log replay: it leaves)
    after = np.arange(11, 91) > last
    np.testing.assert_array_equal(out[:, a, after], np.broadcast_to(xy[a, 11:][after], out[:, a, after].shape))
    # while its token-rate chain holds where it was last seen (no re-anchoring on the stored (0, 0))
    tok_after = 5 * np.arange(3, 19) > last
    if tok_after.any():
      held = o.pos[:, a, 2:][:, tok_after]
      first = held[:, :1]
      np.testing.assert_array_equal(held, np.broadcast_to(first, held.shape))
      assert np.linalg.norm(first - xy[a, 5 * (last // 5)], axis=-1).max() < 0.6  # its last valid token end
  # the chain never goes near the origin, where WOMD stores invalid steps (the scene lies ~3200 m away)
  assert np.linalg.norm(o.pos[:, real, 2:], axis=-1).min() > 3000.0  # decisions (history token 0 may be 0)
  # a track ending mid-token (agent 1, last seen at step 32): the raw log at 31, 32; one ending at a
  # token end (agent 2, step 70) is at its tokenized pose there
  np.testing.assert_allclose(out[:, 1, 31 - 11:33 - 11], np.broadcast_to(xy[1, 31:33], (2, 2, 2)), atol=1e-4)
  assert 0.0 < np.linalg.norm(out[:, 2, 70 - 11] - xy[2, 70], axis=-1).max() < 0.6


def test_tokenized_log_equals_the_engines_log_replay(setup, replay):
  """`tokenized_log` (no model) gives the log-replay rollout's 10 Hz output for every rollout."""
  from decompgail_jax.sim.rollout import tokenized_log
  fn = jax.jit(jax.vmap(tokenized_log, in_axes=(0, None)))
  x, y, z, h = jax.device_get(fn(setup["scenes"], setup["table"]))
  out = replay["out"]
  for got, name in ((x, "x"), (y, "y"), (z, "z"), (h, "heading_10hz")):
    want = np.asarray(getattr(out, name))  # [S, R, A, 80]
    for r in range(2):
      np.testing.assert_allclose(got, want[:, r], rtol=0, atol=1e-5, err_msg=name)


def test_log_replay_min_ade_is_small_on_ending_tracks(replay, setup):
  from decompgail_jax.metrics.evaluate import evaluate_rollouts
  from decompgail_jax.metrics.wosac import Rollouts
  o = _pick(replay["out"], ENDING)
  scene = jax.tree.map(np.asarray, _scene_at(setup["scenes"], ENDING))
  res = evaluate_rollouts([scene], [Rollouts(x=o.x, y=o.y, z=o.z, heading=o.heading_10hz)], "2025")
  # tokenization error only (it was ~1000 m when ended tracks re-anchored on (0, 0)); the log is not exact
  assert 0.0 < res["buckets"]["min_ade"] < 0.5, res["buckets"]["min_ade"]
