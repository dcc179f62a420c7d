"""bin/benchmark profile's helpers: HLO scopes of ops, self times from a real profiler trace, grouping."""
from __future__ import annotations

import collections
import glob
import os
import re

import jax
import jax.numpy as jnp

from benchmarks import profile

HLO = '''HloModule m

%fused_computation.1 (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %mul.3 = f32[4]{0} multiply(%p, %p), metadata={op_name="jit(f)/transpose(jvp(Model))/Model/dense/mul"}
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %add.1 = f32[4]{0} add(%x, %x), metadata={op_name="jit(f)/jvp(Model)/Model/encoder/layer_0/add"}
  %multiply_fusion = f32[4]{0} fusion(%add.1), kind=kLoop, calls=%fused_computation.1
  ROOT %dot.7 = f32[4]{0} add(%multiply_fusion, %x)
}
'''


def test_scopes_and_groups():
  scopes = profile.op_scopes(HLO)
  assert scopes["add.1"].endswith("Model/encoder/layer_0/add")
  assert scopes["multiply_fusion"].endswith("Model/dense/mul")  # from its fused computation's root
  assert "dot.7" not in scopes
  times = collections.Counter({"add.1": 5, "multiply_fusion": 7, "dot.7": 11, "ThunkExecutor::Execute": 100})
  g = profile.group(times, scopes, depth=2)
  assert g == {"FWD Model/encoder": 5, "BWD Model/dense": 7, "[unnamed] dot": 11}  # executor events dropped


def test_self_times_from_a_trace(tmp_path):
  f = jax.jit(lambda x: jnp.tanh(x @ x) @ x)
  x = jnp.ones((256, 256))
  compiled = f.lower(x).compile()
  jax.block_until_ready(compiled(x))
  jax.profiler.start_trace(str(tmp_path))
  for _ in range(3):
    jax.block_until_ready(compiled(x))
  jax.profiler.stop_trace()
  path = sorted(glob.glob(os.path.join(str(tmp_path), "**", "*.xplane.pb"), recursive=True))[-1]
  times = profile.self_times(path)
  ops = {n: t for n, t in times.items() if not n.startswith(profile._SKIP_EVENTS)}
  assert all(t >= 0 for t in times.values())
  names = set(re.findall(r"%([\w.\-]+) = ", compiled.as_text()))
  traced = {n: t for n, t in ops.items() if n in names}  # the module's own ops, by instruction name
  assert traced and sum(traced.values()) > 0
