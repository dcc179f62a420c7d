"""Policies shipped inside the package, by name: `resolve("bc_nano_synthetic")` -> its checkpoint folder.

Each is a params-only Orbax checkpoint (`checkpoints/<step>/{state,config,meta}`, state = {"params"})
with a model card (`MODEL_CARD.md`, `card.json`) and its evaluation JSON, under
`decompgail_jax/assets/<name>/`. Every command and function that takes a checkpoint folder takes
these names too (`train.checkpointing` resolves them).
"""
from __future__ import annotations

import importlib.resources
import os

NAMES = ("bc_nano_synthetic",)
# A config's tokens.vocab_path may name a packaged file as "package:<file>" (so a shipped config is
# independent of where the package is installed).
PACKAGE_PREFIX = "package:"


def asset_path(relative: str) -> str:
  """Absolute path of a file or folder under decompgail_jax/assets/."""
  return str(importlib.resources.files("decompgail_jax") / "assets" / relative)


def path(name: str) -> str:
  """The checkpoint folder of a shipped policy (a ValueError for an unknown name)."""
  if name not in NAMES:
    raise ValueError(f"unknown shipped policy {name!r} (choose from {list(NAMES)})")
  return asset_path(name)


def resolve(name_or_path: str | os.PathLike) -> str:
  """A shipped policy's folder for its name; any other string is returned as given."""
  s = os.fspath(name_or_path)
  return path(s) if s in NAMES and not os.path.exists(s) else s


def resolve_file(p: str) -> str:
  """`package:<file>` -> the packaged file's path; other paths unchanged."""
  return asset_path(p[len(PACKAGE_PREFIX):]) if p.startswith(PACKAGE_PREFIX) else p
