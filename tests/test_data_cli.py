"""bin/inspect_scenario and bin/preprocess: output format, one-line errors, exit codes."""
import json
import os
import subprocess

import data_protos as dp
from decompgail_jax.data import tfrecord

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bin(name, *args):
  return subprocess.run([os.path.join(ROOT, "bin", name), *map(str, args)], capture_output=True, text=True, timeout=120)


def test_inspect_scenario_json_and_text(tmp_path):
  path = tmp_path / "s.tfrecord"
  tfrecord.write_tfrecord(path, [dp.make_scenario("first"), dp.make_scenario("second", num_steps=11, invalid_track=2)])
  r = _bin("inspect_scenario", path, "--index", 1, "--json")
  assert r.returncode == 0, r.stderr
  lines = r.stdout.strip().splitlines()
  assert len(lines) == 1
  s = json.loads(lines[0])
  assert list(s) == ["scenario_id", "num_tracks", "tracks_per_type", "num_valid_at_current", "num_tracks_to_predict",
                     "sdc_track_index", "num_steps", "current_time_index", "map_features_per_kind", "num_map_points"]
  assert s["scenario_id"] == "second" and s["num_tracks"] == 4 and s["num_steps"] == 11
  assert s["tracks_per_type"] == {"vehicle": 1, "pedestrian": 1, "cyclist": 1, "other": 1, "unset": 0}
  assert s["num_valid_at_current"] == 4 and s["num_tracks_to_predict"] == 1 and s["sdc_track_index"] == 0
  assert s["current_time_index"] == 10 and s["num_map_points"] == 63
  assert s["map_features_per_kind"] == {"lane": 4, "road_line": 1, "road_edge": 2, "stop_sign": 1, "crosswalk": 1,
                                        "speed_bump": 1, "driveway": 1}
  r = _bin("inspect_scenario", path)
  assert r.returncode == 0 and "scenario first" in r.stdout
  assert "dynamic map: 91 steps, 2 signalised lanes" in r.stdout and "lane            4 / 35" in r.stdout


def test_inspect_scenario_index_past_the_end(tmp_path):
  path = tmp_path / "s.tfrecord"
  tfrecord.write_tfrecord(path, [dp.make_scenario("only")])
  r = _bin("inspect_scenario", path, "--index", 3)
  assert r.returncode == 2 and r.stdout == ""
  assert r.stderr.count("\n") == 1 and "--index 3 is past the end (the file has 1 records)" in r.stderr


def test_preprocess_wrong_path_is_one_line_exit_2(tmp_path):
  r = _bin("preprocess", "--input", tmp_path / "missing" / "*.tfrecord", "--output", tmp_path / "out")
  assert r.returncode == 2, r.stderr
  assert r.stderr.count("\n") == 1 and "no input files match" in r.stderr and "Traceback" not in r.stderr


def test_preprocess_prints_a_summary(tmp_path):
  (tmp_path / "in").mkdir()
  tfrecord.write_tfrecord(tmp_path / "in" / "a", [dp.make_scenario("x"), b"not a proto", dp.make_scenario("y")])
  r = _bin("preprocess", "--input", tmp_path / "in", "--output", tmp_path / "out", "--workers", 1, "--split", "validation")
  assert r.returncode == 0, r.stderr
  assert "split=validation: 2 scenarios, 1 skipped, 1 shards" in r.stdout
  assert "map pieces/scene: mean 26.0, max 26" in r.stdout
  with open(tmp_path / "out" / "manifest.json") as f:
    assert json.load(f)["scenario_ids"] == ["x", "", "y"]


def test_preprocess_takes_a_training_config_and_uses_its_data_section(tmp_path):
  """configs/bc_shipped.py's own preprocessing commands: the cache gets its data sizes (32 agents)."""
  (tmp_path / "in").mkdir()
  tfrecord.write_tfrecord(tmp_path / "in" / "a", [dp.make_scenario("x")])
  r = _bin("preprocess", "--input", tmp_path / "in", "--output", tmp_path / "out", "--workers", 1,
           "--config", os.path.join(ROOT, "configs", "bc_shipped.py"))
  assert r.returncode == 0, r.stderr
  with open(tmp_path / "out" / "manifest.json") as f:
    cfg = json.load(f)["config"]
  assert (cfg["max_agents"], cfg["max_map_tokens"]) == (32, 512) and "model" not in cfg
