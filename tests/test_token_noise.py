"""SMART's noisy tokenization (`tokens.agent.TokenNoise`) and BC's warm start (`train.init_checkpoint`)."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.errors import UserError
from decompgail_jax.tokens import agent as ta
from decompgail_jax.train import bc, checkpointing, mesh as mesh_lib

from test_tokens_agent import data, tokenize  # noqa: F401  (fixtures)
from test_train_bc_smart import ROOT, TINY, write_dummy_caches


def _tok(data, tokenize, noise):
  xy, head, vel, table = data
  return tokenize(xy, head, jnp.ones((6, 91), bool), vel, jnp.zeros(6, jnp.int32), table, noise=noise)


def test_k1_is_the_plain_chain(data, tokenize):
  plain = _tok(data, tokenize, None)
  k1 = _tok(data, tokenize, ta.TokenNoise(jax.random.key(3), 1, 0.2))
  for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(k1)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_noisy_chain_samples_near_tokens_and_recovers(data, tokenize):
  xy, head, vel, table = data
  plain = _tok(data, tokenize, None)
  noisy = _tok(data, tokenize, ta.TokenNoise(jax.random.key(3), 4, 0.05))
  again = _tok(data, tokenize, ta.TokenNoise(jax.random.key(3), 4, 0.05))
  other = _tok(data, tokenize, ta.TokenNoise(jax.random.key(4), 4, 0.05))
  np.testing.assert_array_equal(np.asarray(noisy.idx), np.asarray(again.idx))  # a function of the key
  assert (np.asarray(noisy.idx) != np.asarray(other.idx)).any()
  assert (np.asarray(noisy.idx) != np.asarray(plain.idx)).mean() > 0.3
  np.testing.assert_array_equal(np.asarray(noisy.valid), np.asarray(plain.valid))
  # Every sampled token is among the 4 nearest to the log from the chain's own (drifted) pose.
  end_box, size = table.end_box[0], table.box_size[0]
  pos, hd = np.asarray(noisy.pos), np.asarray(noisy.heading)
  prev_p = np.concatenate([np.asarray(xy)[:, None, 0], pos[:, :-1]], 1)
  prev_h = np.concatenate([np.asarray(head)[:, None, 0], hd[:, :-1]], 1)
  steps = 5 * (np.arange(18) + 1)
  for a in range(6):
    for k in range(18):
      tgt = ta.box_corners(ta.to_local(jnp.asarray(xy[a, steps[k]]), prev_p[a, k], prev_h[a, k]),
                           ta.wrap_angle(head[a, steps[k]] - prev_h[a, k]), size)
      d = np.asarray(ta.mean_corner_dist(end_box, tgt[None]))
      assert int(noisy.idx[a, k]) in np.argsort(d)[:4]
  # The chain drifts off the log but stays near it (each step re-aims at the log) ...
  plain_err = np.linalg.norm(np.asarray(plain.pos) - np.asarray(plain.gt_pos_raw), axis=-1)
  noisy_err = np.linalg.norm(pos - np.asarray(noisy.gt_pos_raw), axis=-1)
  assert noisy_err.mean() > plain_err.mean() and noisy_err.max() < 3.0
  # ... and the recovery targets from the drifted poses differ from the plain chain's.
  t_noisy, m = ta.recovery_targets(table, noisy.agent_type, noisy.pos, noisy.heading, noisy.valid,
                                   noisy.gt_pos_raw, noisy.gt_head_raw, noisy.gt_valid_raw)
  t_plain, _ = ta.recovery_targets(table, plain.agent_type, plain.pos, plain.heading, plain.valid,
                                   plain.gt_pos_raw, plain.gt_head_raw, plain.gt_valid_raw)
  assert bool(m.any()) and (np.asarray(t_noisy)[np.asarray(m)] != np.asarray(t_plain)[np.asarray(m)]).any()


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
  return write_dummy_caches(tmp_path_factory.mktemp("noise_cache"), (("training", 4), ("validation", 2)))


def _train(root, workdir, extra):
  cfg = load_config(os.path.join(ROOT, f"configs/bc_nano.py:{root}"), TINY + ["train.eval_every=0"] + extra)
  return bc.train_and_evaluate(cfg, str(workdir), mesh=mesh_lib.make_mesh(jax.devices()[:1]))


@pytest.mark.slow
def test_noisy_bc_trains_and_warm_starts(tiny_cache, tmp_path):
  base = _train(tiny_cache, tmp_path / "base", [])
  noisy = _train(tiny_cache, tmp_path / "noisy", ["train.token_noise_k=4"])
  # Same init and keys, only the noise differs: the losses differ.
  assert noisy.last_metrics["loss"] != base.last_metrics["loss"]
  # A warm start begins at update 0 from the given checkpoint's params, with a fresh optimizer.
  warm = _train(tiny_cache, tmp_path / "warm", [f"train.init_checkpoint={tmp_path / 'base'}", "train.init_step=1",
                                                "train.num_steps=1"])
  assert warm.update == 1
  p_init = checkpointing.restore_params(str(tmp_path / "base"), 1)
  p_warm0 = jax.tree.map(np.asarray, p_init)
  moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), warm.state.params, p_warm0)
  assert 0 < max(jax.tree.leaves(moved)) < 0.1  # one small update away from the init, not a fresh draw
  with pytest.raises(UserError, match="init_checkpoint"):
    _train(tiny_cache, tmp_path / "bad", [f"train.init_checkpoint={tmp_path / 'base'}", "model.hidden_dim=16",
                                          "model.head_dim=4"])
  with pytest.raises(UserError, match="token_noise_k"):
    _train(tiny_cache, tmp_path / "bad2", ["train.token_noise_k=0"])
