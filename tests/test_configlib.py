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


def test_dataclass_from_own_section_rejects_unknown_fields():
  """A section of its own holds only the dataclass's fields: a misspelt one is named, never dropped."""
  from decompgail_jax.models.discriminator import DiscConfig
  from decompgail_jax.models.presets import ModelConfig
  from decompgail_jax.sim.config import RolloutConfig
  for cls, name in ((ModelConfig, "model"), (DiscConfig, "disc"), (RolloutConfig, "rollout")):
    with pytest.raises(ValueError, match=rf"unknown {name} config fields \['hiden_dim'\]"):
      cls.from_config({"hiden_dim": 3})
    assert cls.from_config({}) == cls()
  assert RolloutConfig.from_config({"top_k": 5}, temperature=0.5) == RolloutConfig(top_k=5, temperature=0.5)


def test_dataclass_from_shared_section_reads_only_its_fields():
  """config.gail holds both loss configs and the loop's settings; each config reads its own fields."""
  from decompgail_jax.rl.config import DiscLossConfig, PolicyLossConfig
  from decompgail_jax.train.gail_config import gail_config
  from decompgail_jax.train.optim import OptimConfig
  g = gail_config("cache,mean_social", "decomposed").gail
  assert DiscLossConfig.from_config(g).social_weighting == "mean"
  assert PolicyLossConfig.from_config(g) == PolicyLossConfig()
  o = OptimConfig.from_config(g.policy_optim, 7)
  assert (o.learning_rate, o.schedule, o.num_updates) == (g.policy_optim.learning_rate, "constant", 7)
  assert OptimConfig.from_config({"num_steps": 9, "batch_size": 4}).num_updates == 9
  assert configlib.dataclass_from(OptimConfig, {"other": 1}, name="x", shared=True) == OptimConfig()
