"""jaxpr_flops: matmul flops counted through scans, vmap, grad, cond and nested jits, by scope."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.jaxpr_flops import dot_flops

M, K, N = 6, 5, 7


def test_plain_and_batched_dots():
  a, b = jnp.ones((M, K)), jnp.ones((K, N))
  assert dot_flops(lambda a, b: a @ b, a, b) == 2 * M * K * N
  x, y = jnp.ones((3, 4, M, K)), jnp.ones((3, 4, K, N))
  assert dot_flops(lambda x, y: jnp.einsum("abmk,abkn->abmn", x, y), x, y) == 2 * 12 * M * K * N
  # vmap adds a batch dimension to the dot; a jitted inner function is walked
  f = jax.jit(lambda a, b: a @ b)
  assert dot_flops(jax.vmap(f, in_axes=(0, None)), jnp.ones((9, M, K)), b) == 9 * 2 * M * K * N
  assert dot_flops(jax.jit(lambda a: a * 2.0), a) == 0


def test_scan_lengths_multiply_nested():
  w = jnp.ones((K, K))

  def inner(c, _):
    return c @ w, None

  def outer(c, _):
    c, _ = jax.lax.scan(inner, c, None, length=3)
    return c, None

  f = lambda c: jax.lax.scan(outer, c, None, length=4)[0]
  assert dot_flops(f, jnp.ones((M, K))) == 4 * 3 * 2 * M * K * K
  # XLA's cost analysis counts a loop's body once: the reason this counter exists
  xla = jax.jit(f).lower(jnp.ones((M, K))).compile().cost_analysis()
  xla = xla[0] if isinstance(xla, (list, tuple)) else xla
  assert xla["flops"] < 4 * 3 * 2 * M * K * K / 2


def test_grad_counts_forward_and_backward():
  a, b = jnp.ones((M, K)), jnp.ones((K, N))
  # d/da sum(a @ b) needs one more matmul-sized dot (g @ b^T); d/db another
  assert dot_flops(jax.grad(lambda a, b: (a @ b).sum(), argnums=(0, 1)), a, b) == 3 * 2 * M * K * N


def test_cond_takes_costliest_branch_and_while_refuses():
  a = jnp.ones((M, K))
  f = lambda p, a: jax.lax.cond(p, lambda a: (a @ a.T) @ a, lambda a: a + 1.0, a)
  assert dot_flops(f, True, a) == 2 * M * K * M + 2 * M * M * K
  assert dot_flops(lambda p, a: jax.lax.cond(p, lambda a: a + 1.0, lambda a: a @ jnp.ones((K, K)), a), True, a) \
      == 2 * M * K * K
  g = lambda a: jax.lax.while_loop(lambda c: c[0, 0] < 10.0, lambda c: c @ jnp.ones((K, K)), a)
  with pytest.raises(ValueError, match="while loop"):
    dot_flops(g, a)


def test_scanned_flax_layers_by_scope():
  """nn.scan over L layers: every layer's dense counted, keyed by the module path."""
  class Block(nn.Module):
    @nn.compact
    def __call__(self, x, _):
      return nn.Dense(K, name="ff")(x), None

  class Net(nn.Module):
    @nn.compact
    def __call__(self, x):
      x = nn.Dense(K, name="inp")(x)
      x, _ = nn.scan(Block, variable_axes={"params": 0}, split_rngs={"params": True}, length=5)(name="blocks")(x, None)
      return x

  x = jnp.ones((M, 3))
  net = Net()
  params = net.init(jax.random.key(0), x)
  scopes = {}
  total = dot_flops(net.apply, params, x, by_scope=scopes)
  assert total == 2 * M * 3 * K + 5 * 2 * M * K * K
  assert sum(scopes.values()) == total
  by_leaf = {}
  for k, v in scopes.items():
    leaf = [p for p in k.split("/") if p in ("inp", "ff")][-1]
    by_leaf[leaf] = by_leaf.get(leaf, 0) + v
  assert by_leaf == {"inp": 2 * M * 3 * K, "ff": 5 * 2 * M * K * K}
  assert any("blocks" in k for k in scopes)
  np.testing.assert_allclose(jax.jit(net.apply)(params, x), net.apply(params, x))


def test_isolated_dot_seconds_counts_each_shape_times_its_runs():
  from benchmarks.jaxpr_flops import format_rows, isolated_dot_seconds, program_dots

  w, v = jnp.ones((K, K)), jnp.ones((K, N))

  def f(c):
    c, _ = jax.lax.scan(lambda c, _: (c @ w, None), c, None, length=4)
    return c @ v

  dots = program_dots(f, jnp.ones((M, K)))
  assert sorted(m for _, _, m in dots) == [1.0, 4.0]
  total, rows = isolated_dot_seconds(dots, repeats=2)
  assert len(rows) == 2 and sorted(r["count"] for r in rows) == [1.0, 4.0]
  assert rows[0]["seconds"] >= rows[1]["seconds"] > 0.0
  assert total == pytest.approx(sum(r["seconds"] for r in rows))
  by_count = {r["count"]: r for r in rows}
  assert by_count[4.0]["lhs"] == (M, K) and by_count[4.0]["rhs"] == (K, K)
  assert by_count[4.0]["gflops_per_s"] == pytest.approx(2 * M * K * K * 4 / by_count[4.0]["seconds"] / 1e9)
  assert len(format_rows(rows, 1).splitlines()) == 1
