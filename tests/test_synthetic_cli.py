"""bin/make_synthetic and bin/dataset_stats end to end on a tiny dataset."""
import json
import os
import subprocess

import pytest

from decompgail_jax.cli import dataset_stats, make_synthetic
from decompgail_jax.data.synthetic import stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_make_synthetic_with_stats_and_dataset_stats(tmp_path, capsys):
  out = tmp_path / "ds"
  rc = make_synthetic.main(["--output", str(out), "--num-scenarios", "3", "--seed", "2", "--shards", "1",
                            "--split", "val", "--workers", "1", "--stats", "--quiet"])
  assert rc == 0
  assert sorted(os.listdir(out)) == ["val.tfrecord-00000-of-00001", "val_stats.json"]
  st = json.load(open(out / "val_stats.json"))
  assert st["num_scenarios"] == 3
  assert st["collision_rate"]["vehicle_steps"] == 0.0 and st["offroad_rate"]["vehicle_steps"] == 0.0
  assert st["per_type"]["vehicle"]["tracks"] > 0
  assert {"lane", "road_edge", "crosswalk"} <= set(st["map_features_per_scenario"])
  assert dataset_stats.main([str(out), "--json", str(tmp_path / "s.json"), "--quiet"]) == 0
  assert json.load(open(tmp_path / "s.json")) == st
  assert "collision rate" in capsys.readouterr().out
  assert stats.resolve_paths(str(out / "val.tfrecord-*")) == [str(out / "val.tfrecord-00000-of-00001")]


def test_missing_input_is_one_line_error(tmp_path):
  r = subprocess.run([os.path.join(ROOT, "bin", "dataset_stats"), str(tmp_path / "nope")], capture_output=True,
                     text=True)
  assert r.returncode == 2
  assert r.stderr.strip().count("\n") == 0 and "nope" in r.stderr


def test_bad_split_is_one_line_error(tmp_path):
  r = subprocess.run([os.path.join(ROOT, "bin", "make_synthetic"), "--output", str(tmp_path / "o"),
                      "--num-scenarios", "1", "--seed", "0", "--split", "dev", "--quiet"], capture_output=True,
                     text=True)
  assert r.returncode == 2 and "--split" in r.stderr and r.stderr.strip().count("\n") == 0
