"""CAT-K's closed-loop SFT (smart_catk.md 7.2): the 'closest_top_k' rollout and BC's `train.closed_loop_k`.

With k = V the closest-among-top-k rollout is the tokenizer's chain (both take, from the current
pose, the token nearest the log's next box); with k = 1 it is greedy; in between every decision is
among the k most likely and the nearest of them to the log (the most likely where the log ends)."""
import dataclasses
import os
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.errors import UserError
from decompgail_jax.sim.rollout import make_rollout_fn
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import bc, mesh as mesh_lib
from decompgail_jax.xla_options import FAST_COMPILE

from test_sim_rollout import ENDING, V, _pick, _scene_at, setup  # noqa: F401  (fixture)
from test_train_bc_smart import ROOT, TINY, write_dummy_caches


def _closed(setup, k, **kw):
  cfg = dataclasses.replace(setup["cfg"], distribution="closest_top_k", top_k=k, num_rollouts=1, **kw)
  run = make_rollout_fn(setup["model"], cfg, compiler_options=FAST_COMPILE)
  return run(setup["params"], setup["scenes"], setup["keys"], setup["table"])


def test_closest_among_all_tokens_is_the_tokenized_log(setup):
  out = _closed(setup, V)
  for s in (0, 3):
    scene = _scene_at(setup["scenes"], s)
    tok = jax.tree.map(np.asarray, agent_tok.tokenize_scene(scene, setup["table"]))
    o = _pick(out, s)
    full = o.agent_valid & tok.valid.all(-1) & tok.gt_valid_raw.all(-1)  # agents with a whole log
    assert full.sum() >= 3
    np.testing.assert_array_equal(o.idx[0][full], tok.idx[full])
    np.testing.assert_allclose(o.pos[0][full], tok.pos[full], rtol=0, atol=1e-4)


def test_closest_among_one_is_greedy(setup):
  greedy = dataclasses.replace(setup["cfg"], distribution="top_k", top_k=1, num_rollouts=1, return_logits=False)
  g = make_rollout_fn(setup["model"], greedy, compiler_options=FAST_COMPILE)(
      setup["params"], setup["scenes"], setup["keys"], setup["table"])
  c = _closed(setup, 1, return_logits=False)
  np.testing.assert_array_equal(np.asarray(c.idx), np.asarray(g.idx))


def test_each_decision_is_the_nearest_of_the_top_k(setup):
  k = 8
  out = _closed(setup, k)
  table = setup["table"]
  checked = {"near": 0, "greedy": 0}
  for s in (0, ENDING):
    scene = _scene_at(setup["scenes"], s)
    tok = jax.tree.map(np.asarray, agent_tok.tokenize_scene(scene, table))
    o = _pick(out, s)
    for a in np.flatnonzero(o.agent_valid):
      t_type = int(tok.agent_type[a])
      for t in range(16):
        logits = o.logits[0, a, t]
        top = np.argsort(-logits, kind="stable")[:k]
        chosen = int(o.idx[0, a, t + 2])
        assert chosen in top
        if not tok.gt_valid_raw[a, t + 2]:
          assert chosen == top[0]
          checked["greedy"] += 1
          continue
        p, h = o.pos[0, a, t + 1], o.heading[0, a, t + 1]
        rel = agent_tok.to_local(jnp.asarray(tok.gt_pos_raw[a, t + 2]), p, h)
        box = agent_tok.box_corners(rel, agent_tok.wrap_angle(tok.gt_head_raw[a, t + 2] - h), table.box_size[t_type])
        d = np.asarray(agent_tok.mean_corner_dist(table.end_box[t_type][top], box[None]))
        assert d[list(top).index(chosen)] <= d.min() + 1e-5
        checked["near"] += 1
  assert checked["near"] > 100 and checked["greedy"] > 5  # the ending scene's tracks end mid-future


def test_closed_loop_and_noise_are_exclusive(tmp_path):
  cfg = load_config(os.path.join(ROOT, f"configs/bc_nano.py:{tmp_path}"),
                    TINY + ["train.closed_loop_k=4", "train.token_noise_k=4"])
  with pytest.raises(UserError, match=r"train\.closed_loop_k=4 must be in 0\.\.\d+, and 0 with train\.token_noise_k=4"):
    bc.train_and_evaluate(cfg, str(tmp_path / "w"), mesh=mesh_lib.make_mesh(jax.devices()[:1]))


@pytest.mark.slow
def test_closed_loop_sft_trains_on_its_own_rollouts(tmp_path):
  root = write_dummy_caches(tmp_path / "cache", (("training", 4), ("validation", 2)))
  def train(workdir, extra):
    cfg = load_config(os.path.join(ROOT, f"configs/bc_nano.py:{root}"), TINY + ["train.eval_every=0"] + extra)
    return bc.train_and_evaluate(cfg, str(workdir), mesh=mesh_lib.make_mesh(jax.devices()[:1]))
  plain = train(tmp_path / "plain", [])
  closed = train(tmp_path / "closed", ["train.closed_loop_k=4"])
  m = closed.last_metrics
  assert np.isfinite(m["loss"]) and m["loss"] != plain.last_metrics["loss"]
  # Same params, same keys: the training chain is the only difference, so the first losses differ too.


def _clsft(*args):
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu")
  return subprocess.run([os.path.join(ROOT, "bin", "train_clsft"), *map(str, args)], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=300)


def test_train_clsft_refuses_plain_bc_and_a_missing_start(tmp_path):
  r = _clsft("--config", f"configs/bc_nano.py:{tmp_path}", "--workdir", tmp_path / "w")
  assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
      f"train_clsft: error: configs/bc_nano.py:{tmp_path}: train.closed_loop_k=0: closed-loop SFT needs k >= 1 "
      "(configs/clsft.py sets 32; plain BC is bin/train_bc)")
  r = _clsft("--config", f"configs/bc_nano.py:{tmp_path}", "--workdir", tmp_path / "w", "train.closed_loop_k=4")
  assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
      f"train_clsft: error: {tmp_path / 'w'}: no checkpoint to resume and no policy to start from; pass --init BC_WORKDIR")
  assert not (tmp_path / "w").exists()
