"""End to end on the real model at tiny sizes: BC over a cache of dummy scenes, then the README's
"Use from research code" snippet (README.md) executed verbatim on the checkpoint."""
import os
import re

import jax
import numpy as np
import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.data import cache
from decompgail_jax.data.scene import dummy_scene
from decompgail_jax.train import bc, checkpointing, mesh as mesh_lib, metrics_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["data.max_agents=8", "data.max_map_tokens=32", "data.max_edge_points=16", "data.max_lane_points=16",
        "data.max_signal_lanes=2", "tokens.vocab_size=32", "tokens.vocab_path=''", "model.vocab_size=32", "model.num_agent_layers=1",
        "model.num_map_layers=1", "model.num_freq_bands=8", "model.hidden_dim=32", "model.head_dim=8",
        "model.k_map_map=8", "model.k_map_agent=8", "model.k_agent_agent=4", "train.global_batch=2",
        "train.num_steps=2", "train.log_every=1", "train.eval_every=2", "train.checkpoint_every=1",
        "train.progress=False", "data.loader.read_threads=1", "data.loader.device_prefetch=0"]


def write_dummy_caches(root, sizes=(("training", 6), ("validation", 3))):
  """One shard of dummy scenes (6 real agents) per split under `root`; split i's rng is seeded by its size."""
  for split, n in sizes:
    os.makedirs(root / split)
    rng = np.random.default_rng(n)
    cache.write_shard(str(root / split / f"s0{cache.SHARD_SUFFIX}"),
                      [cache.encode_scene(dummy_scene(rng, num_real_agents=6)) for _ in range(n)])
  return root


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
  root = write_dummy_caches(tmp_path_factory.mktemp("cache"))
  cfg = load_config(os.path.join(ROOT, f"configs/bc_nano.py:{root}"), TINY)
  workdir = tmp_path_factory.mktemp("bc")
  result = bc.train_and_evaluate(cfg, str(workdir), mesh=mesh_lib.make_mesh(jax.devices()[:1]))
  return cfg, workdir, result


@pytest.mark.slow
def test_bc_nano_end_to_end(bc_run):
  cfg, workdir, result = bc_run
  assert result.update == 2 and result.stopped_by is None
  rows = metrics_log.read_jsonl(str(workdir / "metrics.jsonl"))
  train = [r for r in rows if "loss" in r]
  val = [r for r in rows if "val_loss" in r]
  assert [r["step"] for r in train] == [1, 2] and [r["step"] for r in val] == [2]
  # Untrained on V = 32 tokens, the smoothed CE is near ln 32 = 3.47 (it cannot be far below).
  for r in train + [{"loss": val[0]["val_loss"]}]:
    assert 1.0 < r["loss"] < 10.0
  assert train[0]["num_tokens"] > 0
  ckpt = checkpointing.Checkpointer(str(workdir), read_only=True)
  assert ckpt.all_steps() == [1, 2] and ckpt.best_step() == 2
  assert ckpt.read_config(2)["model"]["vocab_size"] == 32
  ckpt.close()


@pytest.mark.slow
def test_research_code_snippet(bc_run):
  _, workdir, result = bc_run
  text = open(os.path.join(ROOT, "README.md")).read()
  snippet = re.search(r"research-snippet-begin -->\n```python\n(.*?)```", text, re.S).group(1)
  env = {"workdir": str(workdir)}
  exec(compile(snippet, "README.md", "exec"), env)
  logits, next_token, map_feat = env["logits"], env["next_token"], env["map_feat"]
  assert logits.shape == (2, 8, 18, 32) and next_token.shape == (2, 8, 18)
  assert map_feat.shape[:2] == (2, 32) and np.isfinite(np.asarray(logits)).all()
  # The restored params are the trained ones.
  got = env["params"]
  want = jax.device_get(result.state.params)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
