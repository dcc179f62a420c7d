"""Loading `ml_collections` config files: `path/to/file.py[:arg]` plus `key=value` overrides.

`configs/NAME.py` (or a bare `NAME.py`) names the repository's top-level configs/ folder from any
working directory (`config_file`)."""
from __future__ import annotations

import ast
import dataclasses
import importlib.util
import os
from typing import Sequence

import ml_collections

from decompgail_jax.errors import UserError

# The top-level configs/ of the checkout this package is imported from (next to bin/ and tests/).
CONFIGS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def config_file(path: str) -> str:
  """The file a config spec's path (the part before `:ARG`) names: `path` itself if it is a file
  (relative to the working directory, or absolute); else, for `configs/NAME.py` or a bare `NAME.py`,
  `CONFIGS_DIR/NAME.py`. Neither is a one-line `UserError` naming `path`."""
  if os.path.isfile(path):
    return path
  head, name = os.path.split(os.path.normpath(path))
  if head in ("", "configs") and name.endswith(".py") and os.path.isfile(os.path.join(CONFIGS_DIR, name)):
    return os.path.join(CONFIGS_DIR, name)
  raise UserError(f"{path}: config file not found")


def load_config(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
  """Loads `FILE.py[:ARG]` (found by `config_file`) by calling its `get_config(ARG)`, then applies
  `a.b=value` overrides.

  The result is locked: an override of a key that does not exist is a one-line `UserError`. Errors
  name the path as given.
  """
  path, _, arg = spec.partition(":")
  file = config_file(path)
  mod_spec = importlib.util.spec_from_file_location(f"_config_{abs(hash(file))}", file)
  mod = importlib.util.module_from_spec(mod_spec)
  try:
    mod_spec.loader.exec_module(mod)
  except Exception as e:
    raise UserError(f"{path}: cannot load config ({type(e).__name__}: {e})") from None
  if not hasattr(mod, "get_config"):
    raise UserError(f"{path}: no get_config() function")
  try:
    cfg = mod.get_config(arg) if arg else mod.get_config()
  except (KeyError, ValueError) as e:
    raise UserError(f"{path}: bad config argument {arg!r} ({e})") from None
  cfg = ml_collections.ConfigDict(cfg)
  apply_overrides(cfg, overrides, source=spec)
  cfg.lock()
  return cfg


def dataclass_from(cls, section=None, *, name: str, shared: bool = False, **overrides):
  """`cls(...)` (a config dataclass) from a ConfigDict / dict `section`, then keyword `overrides`.

  A section of its own (`shared=False`: config.model, config.disc, config.rollout) holds only `cls`'s
  fields; any other key is a ValueError naming `name` and the key, so a misspelt field never falls back
  to its default silently. A shared section (`config.train`, `config.gail`) also holds other settings,
  so only `cls`'s fields are read from it. Fields the section lacks keep the dataclass defaults.
  """
  d = {} if section is None else dict(section.to_dict() if hasattr(section, "to_dict") else section)
  names = {f.name for f in dataclasses.fields(cls)}
  if shared:
    d = {k: v for k, v in d.items() if k in names}
  d.update(overrides)
  extra = sorted(set(d) - names)
  if extra:
    raise ValueError(f"unknown {name} config fields {extra}")
  return cls(**d)


def _parse_value(text: str):
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def apply_overrides(cfg: ml_collections.ConfigDict, overrides: Sequence[str], source: str = "config") -> None:
  for ov in overrides:
    key, eq, value = ov.partition("=")
    if not eq:
      raise UserError(f"{source}: override {ov!r} is not of the form key=value")
    node = cfg
    parts = key.split(".")
    for p in parts[:-1]:
      if p not in node:
        raise UserError(f"{source}: no config field {key!r}")
      node = node[p]
    if parts[-1] not in node:
      raise UserError(f"{source}: no config field {key!r}")
    old = node[parts[-1]]
    new = _parse_value(value)
    if isinstance(old, bool) and not isinstance(new, bool):
      raise UserError(f"{source}: field {key!r} wants a bool, got {value!r}")
    if isinstance(old, (int, float)) and not isinstance(old, bool) and isinstance(new, (int, float)):
      new = type(old)(new) if isinstance(old, float) else new
    try:
      node[parts[-1]] = new
    except (TypeError, ValueError) as e:
      raise UserError(f"{source}: bad value {value!r} for field {key!r} ({e})") from None
