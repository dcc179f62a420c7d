"""GAIL fine-tuning end to end at tiny sizes (configs/decompgail.py:ROOT,tiny): bin/train_gail from a
tiny BC checkpoint writes the documented JSONL keys; resume equals uninterrupted bit for bit; one
iteration on 8 fake CPU devices equals the single-device one; the README snippet runs.

The 8-device iteration compiles once for the module (`make_iteration_fn` is cached per spec and
mesh); the single-device comparison compiles a second time."""
import dataclasses
import os
import re

import jax
import numpy as np
import pytest

from decompgail_jax.cli import train_gail as cli
from decompgail_jax.configlib import load_config
from decompgail_jax.data import cache
from decompgail_jax.data.loader import SceneLoader
from decompgail_jax.data.scene import Scene, dummy_scene
from decompgail_jax.models.policy import SmartPolicy, fast_init
from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import checkpointing, gail, mesh as mesh_lib, metrics_log, optim
from decompgail_jax.train.bc import default_train_config
from decompgail_jax.train.smart_task import load_vocabulary
from decompgail_jax.train.state import TrainState

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEYS = ["disc/expert_scene_mean", "disc/expert_scene_std", "disc/policy_scene_mean", "disc/policy_scene_std",
        "disc/expert_inter_mean", "disc/expert_inter_std", "disc/policy_inter_mean", "disc/policy_inter_std",
        "disc/policy_score_mean", "disc/policy_score_std", "disc/loss", "reward/mean", "reward/std",
        "ppo/clip_fraction", "ppo/approx_kl", "ppo/entropy", "ppo/value_loss", "ppo/policy_loss", "bc/loss"]


def _scene(rng, index: int) -> Scene:
  """A dummy scene with a road edge (the metrics need one) and its index."""
  d = dummy_scene(rng, max_agents=8, max_map_tokens=32, max_edge_points=16, max_lane_points=16, max_signal_lanes=2,
                  num_real_agents=6).to_dict()
  d["edge_xyz"] = np.stack([np.linspace(-60, 60, 16), np.full(16, -45.0), np.zeros(16)], -1).astype(np.float32)
  d["edge_poly"] = np.zeros(16, np.int32)
  d["scenario_index"] = np.int32(index)
  return Scene.from_dict(d)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  """A cache (8 training, 2 validation scenes), a tiny BC checkpoint and the tiny GAIL config."""
  root = tmp_path_factory.mktemp("cache")
  for split, n in (("training", 8), ("validation", 2)):
    os.makedirs(root / split)
    rng = np.random.default_rng(n)
    cache.write_shard(str(root / split / f"s0{cache.SHARD_SUFFIX}"), [cache.encode_scene(_scene(rng, i)) for i in range(n)])
  spec_arg = os.path.join(ROOT, f"configs/decompgail.py:{root},tiny")
  config = load_config(spec_arg)
  # A BC checkpoint as bin/train_bc writes it (params drawn by fast_init; BC itself is tested elsewhere).
  vocab = load_vocabulary(config.tokens)
  table = agent_tok.vocab_table(vocab)
  model = SmartPolicy(gail.GailSpec.from_config(config).model)
  mt, _, inp = gail.template_inputs(config, table, config.model.hidden_dim)
  params = fast_init(model, 0, mt, inp)["params"]
  tx = optim.policy_optimizer(default_train_config())
  bc_dir = tmp_path_factory.mktemp("bc")
  ck = checkpointing.Checkpointer(str(bc_dir), config=config, vocab_hash=vocab.content_hash, keep_best=0,
                                  async_save=False)
  ck.save(3, TrainState(step=jax.numpy.int32(3), params=params, opt_state=tx.init(params), key=jax.random.key(0)))
  ck.close()
  return dict(root=root, spec_arg=spec_arg, config=config, bc=str(bc_dir), params=params, vocab=vocab)


STAGES = ("jit(collect_stage)", "jit(disc_stage)", "jit(policy_stage)")


@pytest.fixture
def stage_compiles():
  """Backend compiles of the three GAIL stages while the test runs: a list of jit names."""
  seen, on = [], [True]

  def listener(event, duration, fun_name=None, **kw):
    if on[0] and event == "/jax/core/compile/backend_compile_duration" and fun_name in STAGES:
      seen.append(fun_name)

  jax.monitoring.register_event_duration_secs_listener(listener)
  yield seen
  on[0] = False  # jax.monitoring has no public unregister


@pytest.mark.slow
def test_bin_train_gail_writes_the_documented_keys(world, tmp_path, stage_compiles):
  # gail.precompile from the config alone (no data, no checkpoint: abstract inputs) leaves the run
  # nothing to compile, so the demo can compile a fine-tune's stages while BC trains.
  secs = gail.precompile(world["config"])
  assert sorted(secs) == ["collect", "disc", "policy"]
  assert sorted(stage_compiles) == sorted(STAGES)  # first in this module: each compiled here, once
  wd = tmp_path / "gail"
  rc = cli.main(["--config", world["spec_arg"], "--init", world["bc"], "--workdir", str(wd)])
  assert rc == 0
  assert sorted(stage_compiles) == sorted(STAGES), "the run compiled a stage again"
  rows = metrics_log.read_jsonl(str(wd / "metrics.jsonl"))
  train = [r for r in rows if "disc/loss" in r]
  evals = [r for r in rows if "eval/metametric" in r]
  assert [r["step"] for r in train] == [1, 2] and [r["step"] for r in evals] == [2]
  for r in train:
    missing = [k for k in KEYS if not isinstance(r.get(k), float)]
    assert not missing, missing
    for k in ("disc/policy_scene_mean", "disc/expert_inter_mean"):
      assert 0.0 < r[k] < 1.0
    assert r["reward/mean"] > 0.0  # softplus terms are positive
    # Teacher-forced log-probs reproduce the rollout's: the first (only) PPO epoch starts at ratio 1.
    assert r["ppo/clip_fraction"] == 0.0 and abs(r["ppo/approx_kl"]) < 1e-4
  assert 0.0 < evals[0]["eval/metametric"] <= 1.0 and "eval/min_average_displacement_error" in evals[0]
  ck = checkpointing.Checkpointer(str(wd), read_only=True)
  assert ck.all_steps() == [1, 2]
  ck.close()
  # The policy moved away from the BC init, the frozen map encoder did not.
  run = gail.load_run(str(wd))
  bc = world["params"]
  same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                          zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  assert same(run.policy_params["map_encoder"], bc["map_encoder"])
  assert not same(run.policy_params["agent_decoder"], bc["agent_decoder"])
  world["gail_workdir"] = str(wd)


@pytest.mark.slow
def test_score_batch_gives_the_scores_an_iteration_trained_on(world, stage_compiles):
  # gail.score_batch (the demo's figures) runs a run's own collect and discriminator stages: from
  # checkpoint 1, with the run's key, step 1 and the second training batch, its scores and rewards
  # are the ones iteration 2 logged, and a process that trained the run compiles nothing for it.
  if "gail_workdir" not in world:
    pytest.skip("needs test_bin_train_gail_writes_the_documented_keys first")
  wd = world["gail_workdir"]
  run = gail.load_run(wd, step=1, mesh=mesh_lib.make_mesh())
  g = run.config.gail
  S = int(g.global_batch)
  batch = next(iter(SceneLoader(g.train_cache, S, seed=int(g.seed), train=True, device_put=False, start_batch=1)))
  ro, scored = jax.device_get(gail.score_batch(run, batch, run.state.key, step=1))
  assert stage_compiles == []
  rows = metrics_log.read_jsonl(os.path.join(wd, "metrics.jsonl"))
  row = next(r for r in rows if r["step"] == 2 and "disc/loss" in r)
  pol = scored["policy"]
  valid = np.asarray(pol.valid)
  assert valid.shape == np.asarray(scored["reward"]).shape and valid.any()
  score = 1.0 / (1.0 + np.exp(-np.asarray(pol.scene_logit, np.float64)))
  np.testing.assert_allclose(score[valid].mean(), row["disc/policy_scene_mean"], rtol=1e-5)
  np.testing.assert_allclose(np.asarray(scored["reward"])[valid].mean(), row["reward/agent_mean"], rtol=1e-5)
  assert np.all(np.asarray(scored["reward"])[~valid] == 0.0)
  R, A = valid.shape[1], valid.shape[2]
  assert np.asarray(ro.x).shape == (S, R, A, 80)


def _leaves(state):
  return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
          for x in jax.tree.leaves(jax.device_get(state))]


@pytest.mark.slow
def test_resume_equals_uninterrupted(world, tmp_path):
  config = load_config(world["spec_arg"], ["gail.eval_every=0"])
  full = gail.train_and_evaluate(config, str(tmp_path / "a"), init=world["bc"])
  part = gail.train_and_evaluate(config, str(tmp_path / "b"), init=world["bc"], max_iterations=1)
  assert full.iteration == 2 and part.iteration == 1
  resumed = gail.train_and_evaluate(config, str(tmp_path / "b"), init=None)  # resumes from checkpoint 1
  assert resumed.iteration == 2
  for x, y in zip(_leaves(full.state), _leaves(resumed.state)):
    np.testing.assert_array_equal(x, y)
  a = metrics_log.read_jsonl(str(tmp_path / "a" / "metrics.jsonl"))
  b = metrics_log.read_jsonl(str(tmp_path / "b" / "metrics.jsonl"))
  assert [r["disc/loss"] for r in a] == [r["disc/loss"] for r in b]


@pytest.mark.slow
def test_sharded_iteration_equals_single_device(world):
  config = world["config"]
  spec = gail.GailSpec.from_config(config)
  table = agent_tok.vocab_table(world["vocab"])
  batch = next(iter(SceneLoader(config.gail.train_cache, 8, seed=int(config.gail.seed), device_put=False,
                                read_threads=1, device_prefetch=0)))
  out = {}
  for n in (8, 1):
    mesh = mesh_lib.make_mesh(jax.devices()[:n])
    state, _ = gail.initial_state(config, spec, world["bc"], table, world["vocab"].content_hash, mesh)
    fn = gail.make_iteration_fn(spec, mesh, True)
    t = jax.device_put(table, mesh_lib.replicated(mesh))
    state, m = fn(state, mesh_lib.shard_batch(batch, mesh), t)
    out[n] = (jax.device_get(state), jax.device_get(m))
  (s8, m8), (s1, m1) = out[8], out[1]
  for k in KEYS:
    np.testing.assert_allclose(m8[k], m1[k], rtol=2e-4, atol=1e-5, err_msg=k)
  # Adam's first update moves each weight by about lr * g / |g| (policy lr 5e-5, discriminator 1e-4): where a gradient is
  # ~0, the all-reduce's summation order can move that weight by a small fraction of lr
  for x, y in zip(jax.tree.leaves((s8.policy_params, s8.disc_params)), jax.tree.leaves((s1.policy_params, s1.disc_params))):
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=5e-6)


@pytest.mark.slow
def test_research_snippet(world):
  if "gail_workdir" not in world:
    pytest.skip("needs test_bin_train_gail_writes_the_documented_keys")
  text = open(os.path.join(ROOT, "README.md")).read()
  snippet = re.search(r"gail-snippet-begin -->\n```python\n(.*?)```", text, re.S).group(1)
  env = {"workdir": world["gail_workdir"]}
  exec(compile(snippet, "README.md", "exec"), env)
  S, I, r, rs = env["scene_realism"], env["interaction_realism"], env["r"], env["r_social"]
  R = world["config"].rollout.num_rollouts
  assert S.shape == (2, R, 8, 16) and I.shape[:4] == (2, R, 8, 16) and r.shape == rs.shape == (2, R, 8, 16)
  valid = np.asarray(env["policy"].valid)
  S, r = np.asarray(S), np.asarray(r)
  assert ((S > 0) & (S < 1))[valid].all() and (r[valid] > 0).all() and (r[~valid] == 0).all()
  # r = -log(1 - S) - sum_j w_ij log(1 - I_ij) >= -log(1 - S)
  assert (r[valid] >= -np.log1p(-S[valid]) - 1e-5).all()


def test_stage_specs_share_what_methods_share():
  """DecompGAIL and PS-GAIL (any K) share the compiled rollout and policy update; a setting a stage
  reads changes that stage's key only."""
  specs = {v: gail.GailSpec.from_config(load_config(os.path.join(ROOT, f), ov))
           for v, f, ov in (("decomp", "configs/decompgail.py:x", []), ("ps5", "configs/ps_gail.py:x,k5", []),
                            ("clip", "configs/decompgail.py:x", ["gail.clip=0.3"]),
                            ("social", "configs/decompgail.py:x", ["gail.social_weighting=none"]),
                            ("gamma", "configs/decompgail.py:x", ["gail.gamma=0.9"]),
                            ("map", "configs/decompgail.py:x", ["gail.unfreeze_map=True"]))}
  c, d, p = gail.stage_specs(specs["decomp"])
  c5, d5, p5 = gail.stage_specs(specs["ps5"])
  assert c == c5 and p == p5 and d != d5
  cc, dc, pc = gail.stage_specs(specs["clip"])
  assert cc == c and dc == d and pc != p
  cs, ds, ps = gail.stage_specs(specs["social"])
  assert cs == c and ps == p and ds != d
  # GAE is the discriminator stage's (with the rewards); the map encoder's freeze is the policy stage's
  cg, dg, pg = gail.stage_specs(specs["gamma"])
  assert cg == c and pg == p and dg != d and dg.disc_loss.gamma == 0.9
  cm, dm, pm = gail.stage_specs(specs["map"])
  assert cm == c and dm == d and pm != p and pm.policy_loss.unfreeze_map
  # disc.runtime_k: PS-GAIL's neighbour counts share one discriminator stage (k passed at run time).
  ps = lambda k, ov: gail.GailSpec.from_config(load_config(os.path.join(ROOT, f"configs/ps_gail.py:x,{k}"), ov))
  assert gail.stage_specs(ps("k5", []))[1] != gail.stage_specs(ps("all", []))[1]
  shared = {k: ps(k, ["disc.runtime_k=True"]) for k in ("k5", "all")}
  assert gail.stage_specs(shared["k5"])[1] == gail.stage_specs(shared["all"])[1]
  assert [gail.neighbour_limit(shared[k]) for k in ("k5", "all")] == [5, np.iinfo(np.int32).max]
  # The BC term's noisy tokenization is read by the collect stage only.
  cn, dn, pn = gail.stage_specs(gail.GailSpec.from_config(load_config(os.path.join(ROOT, "configs/decompgail.py:x"),
                                                                      ["gail.bc_token_noise_k=16"])))
  assert cn != c and cn.bc_noise_k == 16 and dn == d and pn == p


def test_loss_configs_read_the_gail_section():
  """The two stages' loss configs split `config.gail`'s loss fields, each at its default there."""
  g = load_config(os.path.join(ROOT, "configs/decompgail.py:x")).gail
  assert DiscLossConfig.from_config(g) == DiscLossConfig() and PolicyLossConfig.from_config(g) == PolicyLossConfig()
  names = [f.name for cls in (DiscLossConfig, PolicyLossConfig) for f in dataclasses.fields(cls)]
  assert len(set(names)) == len(names)
  with pytest.raises(ValueError, match="gail.social_weighting='max'"):
    DiscLossConfig(social_weighting="max")


def test_bc_noise_changes_the_bc_term_only(world):
  """gail.bc_token_noise_k: the BC inputs and targets come from the noisy chain; the discriminator's
  expert and the rollouts are those of a run without it."""
  config = world["config"]
  spec = gail.GailSpec.from_config(config)
  noisy = dataclasses.replace(spec, bc_noise_k=4, bc_noise_temperature=0.05)
  table = agent_tok.vocab_table(world["vocab"])
  rng = np.random.default_rng(5)
  from decompgail_jax.data.loader import Batch, stack_scenes
  batch = Batch(scene=stack_scenes([_scene(rng, i) for i in range(2)]), mask=np.ones(2, bool))
  key = jax.random.key(1)
  plain_d = jax.jit(lambda p, b, k: gail.collect(p, b, table, k, spec=spec))(world["params"], batch, key)
  noisy_d = jax.jit(lambda p, b, k: gail.collect(p, b, table, k, spec=noisy))(world["params"], batch, key)
  same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  assert same(plain_d.expert, noisy_d.expert) and same(plain_d.policy, noisy_d.policy)
  assert same(plain_d.actions, noisy_d.actions)
  assert not same(plain_d.bc_inputs.pos, noisy_d.bc_inputs.pos)
  assert np.array_equal(np.asarray(plain_d.bc_mask), np.asarray(noisy_d.bc_mask))


@pytest.mark.slow
def test_disc_warmup_trains_the_discriminator_alone(world, tmp_path):
  """A warm-up iteration (train_policy=False) leaves the policy and its optimizer bit for bit as
  they were and moves the discriminator; disc_steps=2 moves it further than 1; the loop's
  gail.disc_warmup_iterations skips the policy update (no PPO keys) for the first iterations only."""
  config = world["config"]
  spec = gail.GailSpec.from_config(config)
  table = agent_tok.vocab_table(world["vocab"])
  batch = next(iter(SceneLoader(config.gail.train_cache, 8, seed=int(config.gail.seed), device_put=False,
                                read_threads=1, device_prefetch=0)))
  mesh = mesh_lib.make_mesh(jax.devices()[:1])
  fn = gail.make_iteration_fn(spec, mesh, True)
  t = jax.device_put(table, mesh_lib.replicated(mesh))
  b = mesh_lib.shard_batch(batch, mesh)
  out = {}
  for steps in (1, 2):
    state, _ = gail.initial_state(config, spec, world["bc"], table, world["vocab"].content_hash, mesh)
    before = jax.device_get(state)  # the stages donate the discriminator's buffers
    new, m = fn(state, b, t, steps, False)
    out[steps] = jax.device_get(new)
    assert int(out[steps].step) == 1 and "disc/loss" in m and "ppo/approx_kl" not in m and "bc/loss" not in m
    for x, y in zip(jax.tree.leaves((before.policy_params, before.policy_opt_state)),
                    jax.tree.leaves((out[steps].policy_params, out[steps].policy_opt_state))):
      np.testing.assert_array_equal(x, y)
    assert not all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(before.disc_params),
                                                         jax.tree.leaves(out[steps].disc_params)))
  assert not all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(out[1].disc_params),
                                                       jax.tree.leaves(out[2].disc_params)))
  cfg = load_config(world["spec_arg"], ["gail.eval_every=0", "gail.disc_warmup_iterations=1"])
  res = gail.train_and_evaluate(cfg, str(tmp_path / "w"), init=world["bc"])
  rows = metrics_log.read_jsonl(str(tmp_path / "w" / "metrics.jsonl"))
  assert res.iteration == 2 and [("bc/loss" in r, "disc/loss" in r) for r in rows] == [(False, True), (True, True)]


def test_disc_schedule_settings_are_checked():
  from decompgail_jax.errors import UserError
  for ov, field in ((["gail.disc_steps=0"], "gail.disc_steps=0"),
                    (["gail.disc_warmup_iterations=2"], "gail.disc_warmup_iterations=2"),
                    (["gail.disc_warmup_iterations=-1"], "gail.disc_warmup_iterations=-1")):
    config = load_config(os.path.join(ROOT, "configs/decompgail.py:x,tiny"), ov)  # tiny: 2 iterations
    with pytest.raises(UserError, match=re.escape(field)):
      gail.check_gail_config(config.gail)
