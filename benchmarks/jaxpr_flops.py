"""Matmul flops of a traced program, counted from its jaxpr with every loop's trip count.

XLA's `cost_analysis()` counts the body of a while loop once, and our programs are loops inside
loops (the rollout's 16-decision scan, each decision's scan over the decoder blocks, BC's scan over
the blocks and its backward pass), so its totals are several times too low. Here every
`dot_general` in the jaxpr is counted as 2 x batch x M x N x K flops and multiplied by the lengths of
the scans around it; nested jaxprs (jit, custom_jvp / custom_vjp, remat, shard_map) are walked.
Only matmuls are counted: they are the bulk of the work, so `flops / gemm_peak` is a floor on the
run time of the program as written (another formulation of the same model may need fewer).

  dot_flops(fn, *args, by_scope=None) -> float
  isolated_dot_seconds(program_dots(fn, *args)) -> (seconds, rows per distinct shape)
"""
from __future__ import annotations

import math
import time

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np


def _dot_general_flops(eqn) -> float:
  (lc, rc), (lb, _) = eqn.params["dimension_numbers"]
  ls, rs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
  contract = math.prod(ls[d] for d in lc)
  batch = math.prod(ls[d] for d in lb)
  lhs_free = math.prod(ls) // max(contract * batch, 1)
  rhs_free = math.prod(rs) // max(contract * batch, 1)
  return 2.0 * batch * lhs_free * rhs_free * contract


def _sub_jaxprs(params):
  for v in params.values():
    for x in (v if isinstance(v, (tuple, list)) else (v,)):
      if isinstance(x, jex.core.ClosedJaxpr):
        yield x.jaxpr
      elif isinstance(x, jex.core.Jaxpr):
        yield x


def _walk(jaxpr, scope: str, mult: float, out: list) -> None:
  """Append (scope, dot_general eqn, times it runs) for every matmul of jaxpr."""
  for eqn in getattr(jaxpr, "jaxpr", jaxpr).eqns:
    name = eqn.primitive.name
    sc = "/".join(x for x in (scope, str(eqn.source_info.name_stack)) if x)
    if name == "dot_general":
      out.append((sc, eqn, mult))
    elif name == "while":
      inner = []
      for j in _sub_jaxprs(eqn.params):
        _walk(j, sc, mult, inner)
      if inner:
        raise ValueError("jaxpr_flops: matmuls inside a while loop (unknown trip count)")
    elif name == "cond":  # the costliest branch
      branches = []
      for b in eqn.params["branches"]:
        branches.append([])
        _walk(b, sc, mult, branches[-1])
      out.extend(max(branches, key=lambda d: sum(_dot_general_flops(e) * m for _, e, m in d), default=[]))
    else:
      # a scan's body runs `length` times; shard_map's body is one device's share
      n = eqn.params["length"] if name == "scan" else eqn.params["mesh"].size if name == "shard_map" else 1
      for j in _sub_jaxprs(eqn.params):
        _walk(j, sc, mult * n, out)


def jaxpr_dots(jaxpr) -> list:
  """[(scope, dot_general eqn, times it runs)] of a (closed) jaxpr, e.g. `jax.jit(f).trace(*args).jaxpr`.

  Scans count `length` times, a cond its costliest branch; a while loop's trip count is not in the
  jaxpr, so matmuls inside one raise ValueError rather than guess."""
  out = []
  _walk(jaxpr, "", 1.0, out)
  return out


def program_dots(fn, *args, **kwargs) -> list:
  """`jaxpr_dots` of one call fn(*args, **kwargs) (traced, not run)."""
  if hasattr(fn, "trace"):  # a jitted function: trace it as it is (its own jit options included)
    return jaxpr_dots(fn.trace(*args, **kwargs).jaxpr)
  return jaxpr_dots(jax.make_jaxpr(fn)(*args, **kwargs))


def dot_flops_of(dots, by_scope: dict | None = None) -> float:
  """Matmul flops of a `jaxpr_dots` list. by_scope: if given, filled with {name-stack scope of each
  dot: flops} (Flax module paths, e.g. "rollout_program/.../blocks/map_agent_attn")."""
  total = 0.0
  for scope, eqn, mult in dots:
    f = mult * _dot_general_flops(eqn)
    total += f
    if by_scope is not None:
      by_scope[scope] = by_scope.get(scope, 0.0) + f
  return total


def dot_flops(fn, *args, by_scope: dict | None = None, **kwargs) -> float:
  """Matmul flops of one call fn(*args, **kwargs) (traced, not run); fn jitted or not."""
  return dot_flops_of(program_dots(fn, *args, **kwargs), by_scope)


def isolated_dot_seconds(dots, repeats: int = 5) -> tuple[float, list]:
  """The time of the program's matmuls if each ran as fast as XLA runs that one dot alone: one
  jitted dot_general per distinct shape (best of `repeats`) times the number of times it runs.
  A floor for this formulation under XLA's kernels, with the rest of the program (gathers,
  softmax, normalization, sampling) counted as free.

  Returns (seconds, rows): rows sorted by time, each dict(seconds, gflops_per_s, count, lhs, rhs,
  scope) for one distinct shape (`scope` is the first dot seen with it)."""
  groups: dict = {}
  for scope, eqn, mult in dots:
    a, b = eqn.invars[0].aval, eqn.invars[1].aval
    sig = (a.shape, a.dtype, b.shape, b.dtype, eqn.params["dimension_numbers"],
           eqn.params.get("preferred_element_type"))
    g = groups.setdefault(sig, dict(count=0.0, flops=_dot_general_flops(eqn), scope=scope))
    g["count"] += mult
  rng = np.random.default_rng(0)
  rows = []
  for (ash, adt, bsh, bdt, dn, pet), g in groups.items():
    f = jax.jit(lambda x, y, dn=dn, pet=pet: jax.lax.dot_general(x, y, dn, preferred_element_type=pet))
    x = jnp.asarray(rng.standard_normal(ash), adt)
    y = jnp.asarray(rng.standard_normal(bsh), bdt)
    jax.block_until_ready(f(x, y))
    best = float("inf")
    for _ in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(f(x, y))
      best = min(best, time.perf_counter() - t0)
    rows.append(dict(seconds=g["count"] * best, gflops_per_s=g["flops"] / best / 1e9, count=g["count"],
                     lhs=ash, rhs=bsh, scope=g["scope"]))
  rows.sort(key=lambda r: -r["seconds"])
  return sum(r["seconds"] for r in rows), rows


def format_rows(rows, top: int) -> str:
  """The `top` costliest rows of `isolated_dot_seconds`, one line each (the model part: the last
  three scope names)."""
  lines = []
  for r in rows[:top]:
    part = "/".join(x for x in r["scope"].split("/") if not x.startswith(("jit(", "pjit", "vmap", "jvp(")))
    lines.append(f"  {r['seconds']:7.3f}s {r['gflops_per_s']:6.1f} GFLOP/s x{r['count']:<5.0f} "
                 f"{r['lhs']} . {r['rhs']}  {'/'.join(part.split('/')[-3:])}")
  return "\n".join(lines)
