"""Golden digests of the synthetic world and of parsing it: a shipped trained policy depends on these bytes.

The digests were taken from the generator and parser before the issue #23 refactor. A change here means
every synthetic dataset (and the policy trained on it) changes too: regenerate deliberately or not at all.
A NumPy upgrade that changes a `Generator` stream would also show up here.
"""
import dataclasses
import hashlib

import numpy as np
import pytest

from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.data.synthetic import generate

# generate_scenario(3, index, "train", max_tracks=32): one corridor, stop4 and signal4 world.
_SCENARIO_SHA256 = {
    0: "e6420690a8bf360a6a1ebb52650e6bf8fd37da449a65d4eaa56e68e2cfcf8765",
    1: "bb32c7adedf83594deaf033c63c7661707ea73c2e6a80043bc1f03183eb58d3a",
    2: "096344f4fc5e78bd470131b1ea5638b6ee8b876de12c7e9b29b1eeb84bccb236",
}
_PARSED_SHA256 = "0741640524bcf3a7effbbeaf282a5fa305b8dee9bf95b5195a34a672ce312799"


def _digest(obj, h=None):
  """sha256 over every field of a parsed Scenario, in declaration order: name, dtype, shape and bytes."""
  h = h or hashlib.sha256()
  for f in dataclasses.fields(obj):
    v = getattr(obj, f.name)
    h.update(f.name.encode())
    if dataclasses.is_dataclass(v):
      _digest(v, h)
    elif isinstance(v, np.ndarray):
      h.update(f"{v.dtype}{v.shape}".encode())
      h.update(np.ascontiguousarray(v).tobytes())
    else:
      h.update(repr(v).encode())
  return h


@pytest.mark.parametrize("index", sorted(_SCENARIO_SHA256))
def test_generated_bytes_are_unchanged(index):
  data = generate.generate_scenario(3, index, "train", max_tracks=32)
  assert hashlib.sha256(data).hexdigest() == _SCENARIO_SHA256[index]


def test_parsed_arrays_are_unchanged():
  sc = parse_scenario(generate.generate_scenario(3, 2, "train", max_tracks=32))
  assert _digest(sc).hexdigest() == _PARSED_SHA256
