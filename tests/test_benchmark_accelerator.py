"""bin/benchmark accelerator: its synthetic WOMD scenes, its copy of the metrics config, and the whole
run at --smoke sizes (every section, JSON and the summary line)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import accelerator
from benchmarks._womd_scenes import Fill, noisy_futures, womd_scene


def test_metrics_config_copy_matches_the_package():
  pytest.importorskip("waymo_open_dataset")
  from benchmarks._metrics_config import copy_2025
  from decompgail_jax.metrics.config import load_config
  assert copy_2025() == load_config("2025")


def test_womd_scene_sizes_and_fill():
  from decompgail_jax.data.scene import scene_shapes
  from decompgail_jax.metrics.evaluate import real_sizes
  f = Fill(**accelerator.SMOKE.fill)
  sc = womd_scene(np.random.default_rng(0), f, 3)
  shapes = scene_shapes(f.max_agents, f.max_map_tokens, f.max_edge_points, f.max_lane_points, f.max_signal_lanes)
  assert {k: (np.shape(v), np.asarray(v).dtype) for k, v in sc.to_dict().items()} == shapes
  assert real_sizes(sc) == {"agents": f.agents, "edge": f.edge_points, "lane": f.lane_points, "lane_len": 3,
                            "signal": f.signals, "eval": f.eval_agents}
  assert int(sc.map_mask.sum()) == f.map_tokens and int(sc.scenario_index) == 3
  r = noisy_futures(sc, 2, np.random.default_rng(0))
  assert r.x.shape == (2, f.max_agents, 80) and np.isfinite(r.x).all()
  with pytest.raises(ValueError, match="edge_points=0"):
    Fill(edge_points=0)


# The per-edge sections are the same builders with model.attention="per_edge" (whose equality with
# the associative form tests/test_models_attention.py checks): the smoke run leaves them out, so it
# compiles 6 programs, not 8; their ratio in the summary is tested below on a hand-made record.
CORE = ("bc", "rollout", "metrics", "gail")


@pytest.mark.slow  # compiles 6 programs (the three GAIL stages and the BC step among them): minutes on 2 busy cores
def test_smoke_run_writes_every_section(tmp_path, capsys):
  # a generous budget: on a loaded machine the smoke sizes must still run every section uncut
  assert accelerator.main(["--smoke", "--out", str(tmp_path), "--budget-s", "3600", "--only", ",".join(CORE)]) == 0
  lines = capsys.readouterr().out.strip().splitlines()
  assert lines[-1].startswith("summary=")
  summary = json.loads(lines[-1][len("summary="):])
  rec = json.loads((tmp_path / "accelerator.json").read_text())
  assert rec["errors"] == {} and rec["cuts"] == [] and rec["summary"] == summary
  assert set(rec["sections"]) == set(CORE)
  for name, r in rec["sections"].items():
    assert r["compile_s"] and all(v > 0 for v in r["compile_s"].values()), name
  assert rec["sections"]["gail"]["compile_s"].keys() == {"collect", "disc", "policy"}
  for k in ("bc_scenes_per_s", "rollout_scenes_per_s", "metrics_per_scene_s", "gail_iteration_s", "split_880_min"):
    assert summary[k] > 0, k
  assert "bc_per_edge_vs_associative" not in summary  # its section did not run
  assert rec["sections"]["metrics"]["scenes"] == accelerator.SMOKE.metrics_scenes


def test_summary_compares_the_attention_forms_at_equal_sizes():
  class Rep:
    data = dict(device={"device_kind": "cpu", "platform": "cpu"}, smoke=True, cuts=[], errors={}, total_s=9.0,
                sections=dict(bc=dict(bc_batch=4, run_s=2.0, scenes_per_s=2.0), bc_per_edge=dict(bc_batch=4, run_s=1.0),
                              rollout=dict(rollout_batch=8, run_s=4.0, scenes_per_s=2.0),
                              rollout_per_edge=dict(rollout_batch=4, run_s=1.0),  # halved after an OOM: not comparable
                              metrics=dict(per_scene_s=0.5)))
  s = accelerator.summarize(Rep(), None)
  assert s["bc_per_edge_vs_associative"] == 0.5 and "rollout_per_edge_vs_associative" not in s
  assert s["split_880_min"] == round(accelerator.SPLIT_SCENES * (1 / 2.0 + 0.5) / 60.0, 4)
  assert s["bc_batch"] == 4 and s["cuts"] == 0 and s["errors"] == []
