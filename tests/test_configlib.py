"""configlib.config_file: `configs/NAME.py` and a bare `NAME.py` find the repository's configs/ from any
working directory; a path that exists is taken as given; anything else is one line naming the path."""
from __future__ import annotations

import os

import pytest

from decompgail_jax import configlib
from decompgail_jax.configlib import config_file, load_config
from decompgail_jax.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_configs_dir_is_the_top_level_one():
  assert configlib.CONFIGS_DIR == os.path.join(ROOT, "configs")


@pytest.mark.parametrize("spec", ["configs/bc_toy.py", "bc_toy.py", "./configs/bc_toy.py"])
def test_load_config_finds_configs_from_another_cwd(tmp_path, monkeypatch, spec):
  monkeypatch.chdir(tmp_path)
  assert config_file(spec.partition(":")[0]) == os.path.join(ROOT, "configs", "bc_toy.py")
  cfg = load_config(spec, ["train.num_steps=3"])
  assert cfg.train.num_steps == 3
  assert cfg.to_dict() == load_config(os.path.join(ROOT, "configs", "bc_toy.py"), ["train.num_steps=3"]).to_dict()


def test_an_existing_path_is_taken_as_given(tmp_path, monkeypatch):
  """A `configs/bc_toy.py` under the working directory wins over the repository's."""
  (tmp_path / "configs").mkdir()
  (tmp_path / "configs" / "bc_toy.py").write_text(
      "import ml_collections\n\ndef get_config(arg=None):\n  return ml_collections.ConfigDict({'mine': arg or 1})\n")
  monkeypatch.chdir(tmp_path)
  assert config_file("configs/bc_toy.py") == "configs/bc_toy.py"
  assert load_config("configs/bc_toy.py:x").mine == "x"
  absolute = str(tmp_path / "configs" / "bc_toy.py")
  assert config_file(absolute) == absolute


@pytest.mark.parametrize("spec", ["configs/no_such.py", "no_such.py", "elsewhere/bc_toy.py", "configs/no_such.py:arg"])
def test_a_missing_config_is_one_line_naming_the_path(tmp_path, monkeypatch, spec):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(UserError) as e:
    load_config(spec)
  path = spec.partition(":")[0]
  assert str(e.value) == f"{path}: config file not found"
  assert "\n" not in str(e.value)
