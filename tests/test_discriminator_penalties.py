"""Gradient penalties (paper appendix B) w.r.t. the discriminator's continuous inputs (each agent
step's pose and token box), averaged over the valid rows only.

Toy d_fn: golden numbers, padded rows inert. Real discriminators (tiny config): finite and
positive, part of the loss, R1 blind to the policy samples and R2 to the expert's, blind to the
content of padded agents / invalid steps and to extra padding, and moved by a valid row's input.
(The unmasked formulas are checked by finite differences in tests/test_rl_losses.py.)"""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.models import discriminator as dl
from decompgail_jax.models.graph import rel_pose
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.testing import tiny_setup
from decompgail_jax.rl import gail_batch as gb
from decompgail_jax.rl import penalties
from decompgail_jax.rl.config import DiscLossConfig

CFG = dl.DiscConfig(hidden_dim=32, num_heads=4, head_dim=8, num_freq_bands=8, mlp_embed_width=32, mlp_width=32,
                    num_temporal_layers=1, num_map_layers=1, num_blocks=1, time_window=4, pl2a_radius=30.0,
                    k_map_agent=8, k_neighbours=4)
GP_KINDS = ("r1", "r2", "wgan_gp")


# ------------------------------------------------------------------------------------------------
# Toy d_fn: golden numbers and masking.

def _gp(kind, d, x_real, x_fake, valid, mix=penalties.mix_rows):
  return float(penalties.gradient_penalty(kind, d, jnp.asarray(x_real, jnp.float32), jnp.asarray(x_fake, jnp.float32),
                                          jax.random.key(0), jnp.asarray(valid), mix))


def test_linear_golden_numbers():
  w = jnp.asarray([3.0, 4.0])  # |w| = 5: every row's gradient is w, wherever it is
  d = lambda x: x @ w
  x_real = [[1.0, 2.0], [3.0, -1.0], [50.0, 60.0]]
  x_fake = [[0.0, 1.0], [-2.0, 5.0], [7.0, 7.0]]
  valid = [True, True, False]
  assert _gp("r1", d, x_real, x_fake, valid) == pytest.approx(12.5, rel=1e-6)  # 0.5 |w|^2 = 0.5 * 25
  assert _gp("r2", d, x_real, x_fake, valid) == pytest.approx(12.5, rel=1e-6)
  assert _gp("wgan_gp", d, x_real, x_fake, valid) == pytest.approx(16.0, rel=1e-6)  # (|w| - 1)^2 = 4^2
  assert _gp("none", d, x_real, x_fake, valid) == 0.0


def test_masked_rows_do_not_count():
  d = lambda x: 0.5 * jnp.sum(x ** 2, -1)  # the gradient of row b is x_b itself
  x = np.asarray([[1.0, 2.0], [2.0, 2.0], [100.0, -7.0]], np.float32)
  valid = np.asarray([True, True, False])
  want = 0.5 * (5.0 + 8.0) / 2  # 0.5 * mean(|(1,2)|^2, |(2,2)|^2) = 3.25 (all rows: 0.5 * 10062 / 3)
  assert _gp("r1", d, x, x, valid) == pytest.approx(want, rel=1e-6)
  assert _gp("r2", d, x, x, valid) == pytest.approx(want, rel=1e-6)
  moved = x.copy()
  moved[2] = (-3e3, 9.0)  # the padded row's content
  assert _gp("r1", d, moved, moved, valid) == pytest.approx(want, rel=1e-6)
  padded = np.concatenate([x, np.full((5, 2), 1e3, np.float32)])  # five more padding rows
  assert _gp("r1", d, padded, padded, np.concatenate([valid, np.zeros(5, bool)])) == pytest.approx(want, rel=1e-6)
  assert _gp("r1", d, x, x, np.zeros(3, bool)) == 0.0  # nothing valid: 0, not NaN


def test_wgan_gp_at_the_mix_over_valid_rows():
  d = lambda x: 0.5 * jnp.sum(x ** 2, -1)
  mid = lambda xr, xf, k: 0.5 * (xr + xf)  # a fixed interpolate: x_hat = midpoints
  x_real = np.asarray([[2.0, 0.0], [0.0, 4.0], [9.0, 9.0]], np.float32)
  x_fake = np.asarray([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]], np.float32)
  valid = np.asarray([True, True, False])
  # x_hat = (1, 0), (0, 2): norms 1 and 2 -> mean((1 - 1)^2, (2 - 1)^2) = 0.5
  assert _gp("wgan_gp", d, x_real, x_fake, valid, mid) == pytest.approx(0.5, rel=1e-5)
  x_real[2], x_fake[2] = (-40.0, 3.0), (8.0, 8.0)
  assert _gp("wgan_gp", d, x_real, x_fake, valid, mid) == pytest.approx(0.5, rel=1e-5)


# ------------------------------------------------------------------------------------------------
# The continuous-input layout and its geometry.

def test_interpolate_continuous_goes_the_short_way_round():
  x_fake = np.zeros(11, np.float32)
  x_real = np.zeros(11, np.float32)
  x_fake[2], x_real[:3], x_real[3:] = -3.0, (4.0, 8.0, 3.0), 1.0
  got = np.asarray(dl.interpolate_continuous(jnp.asarray(x_real), jnp.asarray(x_fake), 0.5))
  # heading: -3 + 0.5 * wrap(3 - (-3)) = -3 + 0.5 * (6 - 2 pi) = -pi (through the seam, not through 0)
  np.testing.assert_allclose(got[:3], [2.0, 4.0, -3.0 + 0.5 * (6.0 - 2 * math.pi)], rtol=1e-6)
  np.testing.assert_allclose(got[3:], 0.5, rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(dl.interpolate_continuous(jnp.asarray(x_real), jnp.asarray(x_fake), 0.0)),
                                x_fake)


def test_continuous_inputs_round_trip():
  s = tiny_setup(num_agents=6, num_real_agents=5, num_map=24)
  x = dl.continuous_inputs(s.agents)
  A, T = s.agents.valid.shape
  assert x.shape == (A, T, dl.CONTINUOUS_DIM)
  np.testing.assert_array_equal(np.asarray(x[..., 2]), np.asarray(s.agents.heading, np.float32))
  back = dl.with_continuous_inputs(s.agents, x)
  for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(s.agents)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_rel_pose_derivative_is_finite_at_coincident_points():
  rng = np.random.default_rng(0)
  src = jnp.asarray(rng.normal(size=(6, 2)) * 5, jnp.float32)
  dst = src.at[:2].set(src[:2])  # rows 0, 1 coincide (a stationary agent's motion, a padded slot)
  dst = dst.at[2:].set(src[2:] + jnp.asarray(rng.normal(size=(4, 2)) * 3, jnp.float32))
  hs, hd = jnp.asarray(rng.uniform(-3, 3, 6), jnp.float32), jnp.asarray(rng.uniform(-3, 3, 6), jnp.float32)
  np.testing.assert_array_equal(np.asarray(dl._rel_pose(src, hs, dst, hd)), np.asarray(rel_pose(src, hs, dst, hd)))
  loss = lambda f: lambda *a: jnp.sum(f(*a) * jnp.asarray([1.0, 2.0, 3.0]))
  plain = jax.grad(loss(rel_pose), argnums=(0, 1, 2, 3))(src, hs, dst, hd)
  safe = jax.grad(loss(dl._rel_pose), argnums=(0, 1, 2, 3))(src, hs, dst, hd)
  assert np.isnan(np.asarray(plain[0][:2])).all()  # sqrt / arctan2 at 0: why `_rel_pose` exists
  for p, q in zip(plain, safe):
    np.testing.assert_allclose(np.asarray(q[2:]), np.asarray(p[2:]), rtol=1e-5, atol=1e-6)  # exact elsewhere
  # at coincidence only the heading difference moves: d/d src_head = 3, d/d dst_head = -3 (weights 1, 2, 3)
  np.testing.assert_array_equal(np.asarray(safe[0][:2]), 0.0)
  np.testing.assert_allclose(np.asarray(safe[1][:2]), 3.0)
  np.testing.assert_allclose(np.asarray(safe[3][:2]), -3.0)


# ------------------------------------------------------------------------------------------------
# Real discriminators (tiny config).

def _pad_agents(tree, n: int, axis: int, fill: float = 5.0):
  """n more agents along `axis` of every [.., A, ..] leaf: invalid (False), other content `fill`."""
  def pad(a):
    widths = [(0, 0)] * a.ndim
    widths[axis] = (0, n)
    value = False if a.dtype == bool else (0 if jnp.issubdtype(a.dtype, jnp.integer) else fill)
    return jnp.pad(a, widths, constant_values=value)
  return jax.tree.map(pad, tree)


@functools.lru_cache(maxsize=None)
def _setup():
  """The tiny policy's scene and its map features (the same for every `_data`; built once)."""
  s = tiny_setup(num_agents=6, num_real_agents=5, num_map=24)
  return s, s.model.apply(s.params, s.map_tokens, method=SmartPolicy.encode_map)


def _data(shift: float = 0.0, expert_shift: float = 0.0, extra_agents: int = 0, edit=None):
  """One scene, one rollout; agent 5 is padding and agent 1 is invalid at steps 6..9 (both samples).
  edit(expert, policy) -> (expert, policy): AgentInputs [A, T] / [1, A, T] changes before masking."""
  s, mf = _setup()
  gap = jnp.zeros_like(s.agents.valid).at[1, 6:10].set(True)
  exp = s.agents.replace(pos=s.agents.pos + expert_shift, valid=s.agents.valid & ~gap)
  pol = jax.tree.map(lambda a: a[None], exp.replace(pos=s.agents.pos + 1.0 + shift, heading=s.agents.heading + 0.2))
  if edit is not None:
    exp, pol = edit(exp, pol)
  exp, pol = _pad_agents(exp, extra_agents, 0), _pad_agents(pol, extra_agents, 1)
  A, T = exp.valid.shape
  z = jnp.zeros((1, A, T - 2))
  d = gb.SceneData(map_tokens=s.map_tokens, map_feats=mf, expert=exp, policy=pol, bc_inputs=exp,
                   bc_targets=jnp.zeros((A, T), jnp.int32), bc_mask=jnp.zeros((A, T), bool),
                   actions=z.astype(jnp.int32), old_logp=z, old_value=z, valid_expert=exp.valid[:, 2:],
                   valid_policy=pol.valid[:, :, 2:])
  return jax.tree.map(lambda a: jnp.asarray(a)[None], d), mf, exp


def _set_rows(agent: int, steps, dpos=(0.0, 0.0), dhead=0.0, dbox=0.0, expert=True, policy=True):
  """An `edit` that moves agent `agent`'s pose / token box at `steps`."""
  def one(inp, lead):
    ix = lead + (agent, steps)
    return inp.replace(pos=inp.pos.at[ix].add(jnp.asarray(dpos)), heading=inp.heading.at[ix].add(dhead),
                       token_box=inp.token_box.at[ix].add(dbox))
  return lambda e, p: (one(e, ()) if expert else e, one(p, (slice(None),)) if policy else p)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["decomposed", "ps_gail"])
def test_penalties_wrt_continuous_inputs_over_valid_rows(kind):
  disc = dl.make_discriminator(dataclasses.replace(CFG, kind=kind))
  data, mf, exp = _data()
  params = dl.init_params(disc, 0, mf, exp)

  @jax.jit
  def gps(data):
    return {k: gb.gradient_penalty(disc, params, data, DiscLossConfig(gradient_penalty=k), jax.random.key(1))
            for k in GP_KINDS}

  base = jax.device_get(gps(data))
  for k in GP_KINDS:
    assert np.isfinite(base[k]) and base[k] > 0, (k, base[k])

  def same(d, why):
    got = jax.device_get(gps(d))
    for k in GP_KINDS:
      np.testing.assert_allclose(got[k], base[k], rtol=2e-6, err_msg=f"{why}: {k}")

  # Padded agent 5 (every step) and real agent 1 at its invalid steps 6..9: content is inert.
  same(_data(edit=_set_rows(5, slice(None), (3.0, -4.0), 1.0, 0.7))[0], "padded agent")
  same(_data(edit=_set_rows(1, slice(6, 10), (3.0, -4.0), 1.0, 0.7))[0], "invalid steps")
  # Moving a valid row (agent 0 at step 5) moves every penalty, pose and token box alike.
  for edit in (_set_rows(0, 5, dpos=(0.5, -0.3)), _set_rows(0, 5, dhead=0.3), _set_rows(0, 5, dbox=0.5)):
    got = jax.device_get(gps(_data(edit=edit)[0]))
    for k in GP_KINDS:
      assert abs(got[k] - base[k]) > 1e-4 * base[k], (k, got[k], base[k])
  # Only the expert's row: R2 differentiates at the rollout alone.
  got = jax.device_get(gps(_data(edit=_set_rows(0, 5, dpos=(0.5, -0.3), policy=False))[0]))
  np.testing.assert_allclose(got["r2"], base["r2"], rtol=2e-6)
  assert abs(got["r1"] - base["r1"]) > 1e-4 * base["r1"]
  # Three more padding agents (their content 5.0 everywhere, within every radius): same penalties.
  padded = jax.device_get(gps(_data(extra_agents=3)[0]))
  for k in GP_KINDS:
    np.testing.assert_allclose(padded[k], base[k], rtol=1e-5, err_msg=k)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["decomposed", "ps_gail"])
def test_gradient_penalties_in_the_loss(kind):
  cfg = dataclasses.replace(CFG, kind=kind)
  disc = dl.make_discriminator(cfg)
  data, mf, exp = _data()
  params = dl.init_params(disc, 0, mf, exp)
  kinds = ("none",) + GP_KINDS

  @jax.jit
  def run(params, data):  # loss values only (the parameter gradient is second order: checked once below)
    out = {}
    for k in kinds:
      loss, aux = gb.disc_loss(params, disc, data, DiscLossConfig(gradient_penalty=k), jax.random.key(1))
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
    g = jax.jit(jax.grad(lambda p: gb.disc_loss(p, disc, data, DiscLossConfig(gradient_penalty="r1"),
                                                jax.random.key(1))[0]))(params)
    norm = float(np.sqrt(sum(np.sum(np.asarray(x) ** 2) for x in jax.tree.leaves(g))))
    assert np.isfinite(norm) and norm > 0
  moved_policy = jax.device_get(run(params, _data(shift=2.0)[0]))
  moved_expert = jax.device_get(run(params, _data(expert_shift=2.0)[0]))
  np.testing.assert_allclose(moved_policy["r1"][2], base["r1"][2], rtol=1e-6)  # R1: expert samples only
  np.testing.assert_allclose(moved_expert["r2"][2], base["r2"][2], rtol=1e-6)  # R2: policy samples only
  assert abs(moved_expert["r1"][2] - base["r1"][2]) > 1e-7 * abs(base["r1"][2])
