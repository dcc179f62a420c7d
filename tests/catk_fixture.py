"""The CAT-K parity fixture (tests/fixtures/catk/) and the tool that made it, for the CAT-K tests."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).parent / "fixtures" / "catk" / "catk_parity.npz"
TOOL = Path(__file__).parents[1] / "tools" / "catk_fixtures.py"


def load() -> dict:
  """Every array of catk_parity.npz."""
  with np.load(FIXTURE) as z:
    return {k: z[k] for k in z.files}


def tool():
  """tools/catk_fixtures.py as a module (numpy-only at import: random_state_dict, our_vocab_token_all, ...)."""
  spec = importlib.util.spec_from_file_location("catk_fixtures", TOOL)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod
