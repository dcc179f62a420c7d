"""The GAIL config variants (configs/decompgail.py, configs/ps_gail.py): every variant sets its fields,
alone and next to any other variant, in either order; contradictory pairs, unknown names and a
second cache root are one-line errors (bin/train_gail: one stderr line, exit 2)."""
import importlib.util
import itertools
import os
import subprocess

import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.data.config import womd_data_config
from decompgail_jax.errors import UserError
from decompgail_jax.train import gail_config as gc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = ("configs/decompgail.py", "configs/ps_gail.py")

# variant -> fields it must set (whatever else is in the arg).
FIELDS = {
    "womd": {"model.name": "tiny", "model.hidden_dim": 128, "model.num_agent_layers": 6, "model.dropout": 0.0,
             "data.max_agents": 128, "data.max_map_tokens": 4096, "disc.hidden_dim": 128, "disc.num_heads": 8,
             "gail.global_batch": 80, "gail.num_iterations": 12174,  # 2 epochs: 2 * (487002 // 80)
             "gail.eval_every": 500, "gail.eval_num_scenes": 880, "gail.eval_batch": 80,
             "gail.checkpoint_every": 500, "rollout.num_rollouts": 1, "eval_rollout.num_rollouts": 32},
    "tiny": {"data.max_agents": 8, "data.max_map_tokens": 32, "tokens.vocab_size": 32, "model.vocab_size": 32,
             "model.num_agent_layers": 1, "model.hidden_dim": 32, "disc.hidden_dim": 32, "disc.num_blocks": 1,
             "gail.global_batch": 8, "gail.num_iterations": 2, "gail.eval_num_scenes": 2, "gail.fast_compile": True,
             "rollout.num_rollouts": 2, "eval_rollout.top_k": 8},
    "no_scene": {"gail.scene_realism": False},
    "no_interaction": {"gail.interaction_realism": False},
    "mean_interaction": {"gail.interaction_weighting": "mean"},
    "no_social": {"gail.social_weighting": "none"},
    "mean_social": {"gail.social_weighting": "mean"},
    "wgan_gp": {"gail.gradient_penalty": "wgan_gp"},
    "r1": {"gail.gradient_penalty": "r1"},
    "r2": {"gail.gradient_penalty": "r2"},
    "unfreeze_map": {"gail.unfreeze_map": True},
    "k5": {"disc.k_neighbours": 5},
    "k10": {"disc.k_neighbours": 10},
    "all": {"disc.k_neighbours": 0},
    "policy_backbone": {"disc.backbone": "policy"},
}
# Pairs that set one field two ways: rejected.
CONTRADICTORY = {frozenset(p) for p in [("womd", "tiny"), ("no_social", "mean_social"), ("wgan_gp", "r1"),
                                        ("wgan_gp", "r2"), ("r1", "r2"), ("k5", "k10"), ("k5", "all"),
                                        ("k10", "all")]}
PS_ONLY = {"policy_backbone"}  # the decomposed discriminator has no policy-backbone form


def _get_config(path):
  spec = importlib.util.spec_from_file_location(f"_cfg_{os.path.basename(path)[:-3]}", os.path.join(ROOT, path))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config


GET = {f: _get_config(f) for f in FILES}


def _field(c, path):
  for p in path.split("."):
    c = c[p]
  return c


def _allowed(f, names):
  return not (f == "configs/decompgail.py" and PS_ONLY & set(names))


def test_the_table_covers_every_variant():
  assert set(FIELDS) == set(gc.VARIANTS)


@pytest.mark.parametrize("f", FILES)
@pytest.mark.parametrize("v", gc.VARIANTS)
def test_each_variant_sets_its_fields(f, v):
  if not _allowed(f, [v]):
    with pytest.raises(ValueError, match="'policy_backbone' needs disc.kind='ps_gail'"):
      GET[f](f"/r,{v}")
    return
  c, base = GET[f](f"/r,{v}"), GET[f]("/r")
  for path, want in FIELDS[v].items():
    assert _field(c, path) == want, (v, path)
  # Each variant changes the default ("all" is PS-GAIL's default neighbour set).
  assert v == "all" or any(_field(base, p) != w for p, w in FIELDS[v].items()), v
  assert c.gail.train_cache == "/r/training" and c.gail.eval_cache == "/r/validation"


@pytest.mark.parametrize("f", FILES)
def test_womd_swaps_in_the_womd_data_section(f):
  assert GET[f]("/r,womd").data.to_dict() == womd_data_config().to_dict()
  assert GET[f]("/r,tiny").data.max_agents == 8


@pytest.mark.parametrize("f", FILES)
def test_every_pair_in_either_order(f):
  checked = 0
  for a, b in itertools.combinations(gc.VARIANTS, 2):
    if not _allowed(f, [a, b]):
      continue
    if frozenset((a, b)) in CONTRADICTORY:
      for x, y in ((a, b), (b, a)):
        with pytest.raises(ValueError) as e:
          GET[f](f"/r,{x},{y}")
        assert str(e.value) == f"GAIL config variants {x!r} and {y!r} contradict each other (choose one)"
      continue
    ab, ba = GET[f](f"/r,{a},{b}"), GET[f](f"/r,{b},{a}")
    assert ab.to_dict() == ba.to_dict(), (a, b)
    for v in (a, b):
      for path, want in FIELDS[v].items():
        assert _field(ab, path) == want, (a, b, path)
    checked += 1
  n = len(gc.VARIANTS) - (0 if f.endswith("ps_gail.py") else len(PS_ONLY))
  assert checked == n * (n - 1) // 2 - len(CONTRADICTORY)


def test_the_reported_order_bug_is_gone():
  # womd used to reset the discriminator section after k5: PS-GAIL silently ran with every neighbour.
  a = load_config(os.path.join(ROOT, "configs/ps_gail.py:/r,k5,womd"))
  b = load_config(os.path.join(ROOT, "configs/ps_gail.py:/r,womd,k5"))
  assert a.disc.k_neighbours == b.disc.k_neighbours == 5 and a.to_dict() == b.to_dict()
  assert a.gail.eval_every == 500  # was swallowed by a comment


@pytest.mark.parametrize("arg, root", [("", "cache"), ("/data/c", "/data/c"), ("k5", "cache"),
                                       ("k5,womd", "cache"), ("/data/c,k5,", "/data/c"), ("nonsense", "nonsense")])
def test_the_first_token_is_the_root_unless_it_is_a_variant(arg, root):
  c = GET["configs/ps_gail.py"](arg or None)
  assert c.gail.train_cache == os.path.join(root, "training")
  assert gc.parse_arg(arg)[0] == root


def test_later_tokens_must_be_variants():
  choices = ", ".join(gc.VARIANTS)
  with pytest.raises(ValueError) as e:
    GET["configs/decompgail.py"]("/r,nonsense")
  assert str(e.value) == f"unknown GAIL config variant 'nonsense' (choose from {choices})"
  with pytest.raises(ValueError, match="unknown GAIL config variant '/other'"):
    GET["configs/decompgail.py"]("k5,/other")  # a root after a variant is no root
  with pytest.raises(UserError) as e:
    load_config(os.path.join(ROOT, "configs/decompgail.py:/r,nonsense"))
  assert "\n" not in str(e.value) and "unknown GAIL config variant 'nonsense'" in str(e.value)


def test_presets_are_applied_first():
  assert gc.parse_arg("/r,k5,womd,no_scene") == ("/r", ("womd", "k5", "no_scene"))
  assert gc.parse_arg("/r,k5,k5") == ("/r", ("k5",))  # a repeat is harmless


def test_bin_train_gail_reports_an_unknown_variant_in_one_line(tmp_path):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  p = subprocess.run(["nice", "-n", "19", os.path.join(ROOT, "bin/train_gail"), "--config",
                      "configs/decompgail.py:/tmp/x,nonsense", "--init", str(tmp_path / "a"), "--workdir",
                      str(tmp_path / "b")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert p.returncode == 2, p.stderr
  lines = p.stderr.strip().splitlines()
  assert len(lines) == 1, p.stderr
  assert lines[0].startswith("train_gail: error: configs/decompgail.py: bad config argument '/tmp/x,nonsense'")
  assert "unknown GAIL config variant 'nonsense'" in lines[0]
  assert not (tmp_path / "b").exists()  # nothing was started
