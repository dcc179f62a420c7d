"""Rewards of the GAIL batch under each Table 2 ablation switch, against hand-computed numbers.

Two agents 5 m apart on the x axis (plus an invisible padding agent), one rollout, D = 2 decisions.
Neighbour sets: each real agent has the other one (d = 5 m). Scene logits s, interaction logits
I given per agent; softplus(x) = -log(1 - sigmoid(x)).
"""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.models.agent_decoder import AgentInputs
from decompgail_jax.rl import gail_batch as gb
from decompgail_jax.rl.config import DiscLossConfig

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
A, T, D = 3, 4, 2


def _inputs():
  pos = np.zeros((1, 1, A, T, 2), np.float32)
  pos[..., 1, :, 0] = 5.0
  valid = np.zeros((1, 1, A, T), bool)
  valid[..., :2, :] = True
  return AgentInputs(pos=jnp.asarray(pos), heading=jnp.zeros((1, 1, A, T)), valid=jnp.asarray(valid),
                     token_box=jnp.zeros((1, 1, A, T, 8)), agent_type=jnp.zeros((1, 1, A), jnp.int32),
                     shape=jnp.ones((1, 1, A, 3)))


def _scores(decomposed=True):
  scene = np.zeros((1, 1, A, D), np.float32)
  scene[..., 0, :] = 1.0     # agent 0: s = 1; agent 1: s = 0
  inter = np.zeros((1, 1, A, D, 2), np.float32)
  inter[..., 0, :, 0] = 2.0  # agent 0's pair with agent 1: I = 2; agent 1's pair with agent 0: I = 0
  idx = np.zeros((1, 1, A, D, 2), np.int32)
  idx[..., 0, :, 0] = 1
  mask = np.zeros((1, 1, A, D, 2), bool)
  mask[..., :2, :, 0] = True
  valid = np.zeros((1, 1, A, D), bool)
  valid[..., :2, :] = True
  return gb.Scores(scene_logit=jnp.asarray(scene), inter_logit=jnp.asarray(inter) if decomposed else None,
                   pair_idx=jnp.asarray(idx), pair_mask=jnp.asarray(mask), pair_dist=jnp.full(idx.shape, 5.0),
                   valid=jnp.asarray(valid))


sp = lambda x: float(np.log1p(np.exp(x)))
W = 10.0 * np.exp(-5.0 / 2.5)  # w_ij = 1.353353
LAM = 1.0 * np.exp(-5.0 / 2.5)  # lambda_ij = 0.135335
# Full DecompGAIL: r_0 = sp(1) + W sp(2) = 1.313262 + 1.353353 * 2.126928 = 4.191746;
#                  r_1 = sp(0) + W sp(0) = 0.693147 * 2.353353 = 1.631220.
R0, R1 = sp(1) + W * sp(2), sp(0) + W * sp(0)


def _rewards(cfg, decomposed=True):
  r, rs = gb.rewards(_scores(decomposed), _inputs(), cfg)
  r, rs = np.asarray(r)[0, 0], np.asarray(rs)[0, 0]
  assert (r[2] == 0).all() and (rs[2] == 0).all()  # the padding agent gets nothing
  return r[:2, 0], rs[:2, 0]


def test_full_decompgail_reward_and_social_reward():
  r, rs = _rewards(DiscLossConfig())
  np.testing.assert_allclose(r, [R0, R1], rtol=1e-6)
  assert R0 == pytest.approx(4.191746, abs=1e-5)
  # r_S0 = r_0 + lambda r_1 = 4.191746 + 0.135335 * 1.631220 = 4.412508
  np.testing.assert_allclose(rs, [R0 + LAM * R1, R1 + LAM * R0], rtol=1e-6)


@pytest.mark.parametrize("variant, want_r, want_rs", [
    # w/o scene realism: r = W sp(I) only.
    ("no_scene", [W * sp(2), W * sp(0)], None),
    # w/o interaction realism: r = sp(s) only.
    ("no_interaction", [sp(1), sp(0)], None),
    # mean interaction realism: w = 1 / |N_i| = 1.
    ("mean_interaction", [sp(1) + sp(2), 2 * sp(0)], None),
    # w/o neighbourhood reward: r_S = r.
    ("no_social", [R0, R1], [R0, R1]),
    # mean neighbourhood reward: lambda = 1 / |N_i| = 1.
    ("mean_social", [R0, R1], [R0 + R1, R1 + R0]),
])
def test_ablation_switches(variant, want_r, want_rs):
  cfg = load_config(os.path.join(ROOT, f"configs/decompgail.py:{variant}"))
  lc = DiscLossConfig.from_config(cfg.gail)
  assert lc != DiscLossConfig()  # the variant is one switch away from the default
  r, rs = _rewards(lc)
  np.testing.assert_allclose(r, want_r, rtol=1e-6)
  if want_rs is None:  # social reward as usual on the ablated agent rewards
    want_rs = [want_r[0] + LAM * want_r[1], want_r[1] + LAM * want_r[0]]
  np.testing.assert_allclose(rs, want_rs, rtol=1e-6)


def test_override_equals_variant():
  a = load_config(os.path.join(ROOT, "configs/decompgail.py:no_scene"))
  b = load_config(os.path.join(ROOT, "configs/decompgail.py"), ["gail.scene_realism=False"])
  assert a.to_dict() == b.to_dict()


def test_ps_gail_reward_is_softplus_of_d():
  # PS-GAIL (no interaction head): r = -log(1 - D) = sp(logit); the interaction switches do not apply.
  for lc in (DiscLossConfig(), DiscLossConfig(scene_realism=False)):
    r, rs = _rewards(dataclasses.replace(lc, social_weighting="none"), decomposed=False)
    np.testing.assert_allclose(r, [sp(1), sp(0)], rtol=1e-6)


def test_discriminator_loss_terms_follow_switches():
  s = _scores()
  # scene BCE with expert = policy scores: mean sp(-s) + mean sp(s) over the 4 valid agent steps
  # = (sp(-1) + sp(0)) / 2 + (sp(1) + sp(0)) / 2.
  scene_term = (sp(-1) + sp(0)) / 2 + (sp(1) + sp(0)) / 2
  for lc, has_scene, has_inter in ((DiscLossConfig(), True, True),
                                   (DiscLossConfig(scene_realism=False), False, True),
                                   (DiscLossConfig(interaction_realism=False), True, False)):
    es, ei, we = gb._terms(s, lc)
    assert (es is not None) == has_scene and (ei is not None) == has_inter
  es, _, _ = gb._terms(s, DiscLossConfig(interaction_realism=False))
  from decompgail_jax.rl.rewards import discriminator_bce
  loss, aux = discriminator_bce(es, es, None, None, None, None, s.valid, s.valid)
  assert float(loss) == pytest.approx(scene_term, rel=1e-6)
