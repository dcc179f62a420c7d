"""xla_options: which XLA options each jitted program gets, and that the CPU level the rollout
programs get (2, for faster compiles) computes what XLA's default level does, to float tolerance."""
import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax import xla_options
from decompgail_jax.models.layers import GraphAttention, gather_standardized, standardize


def test_compiler_options_policy(monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
  assert jax.default_backend() == "cpu"
  level2 = {"xla_backend_optimization_level": 2}
  assert xla_options.ROLLOUT_CPU_LEVEL == 2
  assert xla_options.rollout_compiler_options() == level2
  assert xla_options.compiler_options() is None  # training steps: XLA's default level
  assert xla_options.compiler_options(cpu_level=1) == {"xla_backend_optimization_level": 1}
  assert xla_options.compiler_options(fast=True) == xla_options.rollout_compiler_options(fast=True) == xla_options.FAST_COMPILE
  monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")  # the process chose: keep it
  assert xla_options.rollout_compiler_options() is None
  monkeypatch.delenv("XLA_FLAGS")
  assert xla_options.rollout_compiler_options() == level2
  opts = xla_options.compiler_options(fast=True)
  opts["xla_backend_optimization_level"] = 3  # a copy: callers cannot change the module's constant
  assert xla_options.FAST_COMPILE["xla_backend_optimization_level"] == 0


def test_cpu_level_computes_what_the_default_level_computes():
  """Loss and gradients of a graph-attention layer, compiled at level 2 and at XLA's default (3):
  equal to float32 rounding (not bit for bit: the levels' kernels round differently, ~1e-6
  relative in such checks, so a study's last digits can differ between levels)."""
  rng = np.random.default_rng(0)
  n, k, h = 24, 6, 16
  x = jnp.asarray(rng.normal(size=(n, h)), jnp.float32)
  r = jnp.asarray(rng.normal(size=(n, k, h)), jnp.float32)
  nbr = jnp.asarray(rng.integers(0, n, (n, k)), jnp.int32)
  mask = jnp.asarray(rng.random((n, k)) < 0.8)
  att = GraphAttention(h, 2, 8, dropout=0.0)
  params = jax.jit(att.init)(jax.random.key(1), x, gather_standardized(x, nbr), r, mask)

  def loss(params, x, r):
    return jnp.sum(jnp.tanh(att.apply(params, x, gather_standardized(x, nbr), standardize(r), mask)) ** 2)

  outs = []
  for level in (xla_options.ROLLOUT_CPU_LEVEL, 3):
    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)), compiler_options={"xla_backend_optimization_level": level})
    outs.append(jax.tree.map(np.asarray, f(params, x, r)))
  leaves = [jax.tree.leaves(o) for o in outs]
  assert len(leaves[0]) == len(leaves[1]) > 10
  for a, b in zip(*leaves):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
  assert np.isfinite(leaves[0][0]) and leaves[0][0] > 0
