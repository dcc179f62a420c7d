"""Gradient penalties of both discriminators w.r.t. their node inputs (paper appendix B): finite and
positive, part of the loss, R1 blind to the policy samples and R2 blind to the expert's; the
BCE + penalty gradient is finite. (The penalty formulas are checked by finite differences in
tests/test_rl_losses.py.)"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.models import discriminator as dl
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.testing import tiny_setup
from decompgail_jax.rl import gail_batch as gb
from decompgail_jax.train.gail_config import GailLossConfig

CFG = dl.DiscConfig(hidden_dim=32, num_heads=4, head_dim=8, num_freq_bands=8, mlp_embed_width=32, mlp_width=32,
                    num_temporal_layers=1, num_map_layers=1, num_blocks=1, time_window=4, pl2a_radius=30.0,
                    k_map_agent=8, k_neighbours=4)


def _data(shift: float = 0.0, expert_shift: float = 0.0):
  s = tiny_setup(num_agents=6, num_real_agents=5, num_map=24)
  mf = s.model.apply(s.params, s.map_tokens, method=SmartPolicy.encode_map)
  exp = s.agents.replace(pos=s.agents.pos + expert_shift)
  pol = jax.tree.map(lambda a: a[None], s.agents.replace(pos=s.agents.pos + 1.0 + shift,
                                                          heading=s.agents.heading + 0.2))
  A, T = exp.valid.shape
  D = T - 2
  z = jnp.zeros((1, A, D))
  d = gb.SceneData(map_tokens=s.map_tokens, map_feats=mf, expert=exp, policy=pol, bc_inputs=exp,
                   bc_targets=jnp.zeros((A, T), jnp.int32), bc_mask=jnp.zeros((A, T), bool),
                   actions=z.astype(jnp.int32), old_logp=z, old_value=z, valid_expert=exp.valid[:, 2:],
                   valid_policy=pol.valid[:, :, 2:])
  return jax.tree.map(lambda a: jnp.asarray(a)[None], d), mf, exp


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["decomposed", "ps_gail"])
def test_gradient_penalties(kind):
  cfg = dataclasses.replace(CFG, kind=kind)
  disc = dl.make_discriminator(cfg)
  data, mf, exp = _data()
  params = dl.init_params(disc, 0, mf, exp)
  kinds = ("none", "r1", "r2", "wgan_gp")

  @jax.jit
  def run(params, data):  # loss values only (the parameter gradient is second order: checked once below)
    out = {}
    for k in kinds:
      loss, aux = gb.disc_loss(params, disc, data, GailLossConfig(gradient_penalty=k), jax.random.key(1))
      out[k] = (loss, aux["bce"], aux["gp"])
    return out

  base = jax.device_get(run(params, data))
  assert base["none"][2] == 0.0
  for k in kinds[1:]:
    loss, bce, gp = base[k]
    assert np.isfinite(gp) and gp > 0, (k, gp)
    np.testing.assert_allclose(loss, bce + gp, rtol=1e-6)  # weight 1
    np.testing.assert_allclose(bce, base["none"][1], rtol=1e-6)
  if kind == "decomposed":
    g = jax.jit(jax.grad(lambda p: gb.disc_loss(p, disc, data, GailLossConfig(gradient_penalty="r1"),
                                                jax.random.key(1))[0]))(params)
    norm = float(np.sqrt(sum(np.sum(np.asarray(x) ** 2) for x in jax.tree.leaves(g))))
    assert np.isfinite(norm) and norm > 0
  moved_policy = jax.device_get(run(params, _data(shift=2.0)[0]))
  moved_expert = jax.device_get(run(params, _data(expert_shift=2.0)[0]))
  np.testing.assert_allclose(moved_policy["r1"][2], base["r1"][2], rtol=1e-6)  # R1: expert samples only
  np.testing.assert_allclose(moved_expert["r2"][2], base["r2"][2], rtol=1e-6)  # R2: policy samples only
  assert abs(moved_expert["r1"][2] - base["r1"][2]) > 1e-7 * abs(base["r1"][2])
