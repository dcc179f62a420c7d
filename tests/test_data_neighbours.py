"""data/neighbours.py: sources within each graph's radius per target, and how often a cap binds."""
import json

import numpy as np
import pytest

from decompgail_jax.data import neighbours as nb
from decompgail_jax.data.scene import Scene, dummy_scene

RADII = nb.Radii(map_map=5.0, map_agent=5.0, agent_agent=7.0)


def _scene() -> Scene:
  """6 map tokens, 4 agent slots, everything static, positions (m):

  map (first point): m0 (0, 0), m1 (3, 0), m2 (0, 4), m3 (10, 0), m4 (1, 0) PADDING, m5 (100, 100).
  agents: a0 (0, 0) and a1 (6, 0) valid at every step; a2 (0, 6.5) valid up to step 50 (token steps
  5..50: 10 of 18), zeros after (WOMD's invalid states, i.e. on top of a0); a3 at (1, 1), valid but
  PADDING (agent_mask False). Padded / invalid ones sit close to everything, so counting them shows.
  """
  d = dummy_scene(np.random.default_rng(0), max_agents=4, max_map_tokens=6).to_dict()
  pos = np.array([[0, 0], [3, 0], [0, 4], [10, 0], [1, 0], [100, 100]], np.float32)
  d["map_pos"] = np.repeat(pos[:, None], 3, 1) + np.array([0.0, 2.5, 5.0], np.float32)[None, :, None]
  d["map_mask"] = np.array([1, 1, 1, 1, 0, 1], bool)
  xyz = np.zeros((4, 91, 3), np.float32)
  xyz[1, :, 0] = 6.0
  xyz[2, :51, 1] = 6.5
  xyz[3, :, :2] = 1.0
  valid = np.ones((4, 91), bool)
  valid[2, 51:] = False
  d.update(agent_xyz=xyz, agent_valid=valid, agent_mask=np.array([1, 1, 1, 0], bool))
  return Scene.from_dict(d)


def test_neighbour_counts_golden_excludes_padding_invalid_and_self():
  c = nb.neighbour_counts(_scene(), RADII)
  # map_map (5 m), the 5 valid tokens: m0 <- m1 (3), m2 (4); m1 <- m0 (3), m2 (|(-3, 4)| = 5, on the
  # radius); m2 <- m0, m1; m3 <- none (m1 is 7 away; the padded m4 at 9 is out anyway); m5 <- none.
  np.testing.assert_array_equal(c["map_map"], [2, 2, 2, 0, 0])
  # map_agent (5 m), agent-major over valid (agent, token step): a0 <- m0, m1, m2 (not the padded
  # m4 at 1 m) = 3 at 18 steps; a1 (6, 0) <- m1 (3), m3 (4) = 2 at 18; a2 (0, 6.5) <- m2 (2.5) = 1
  # at its 10 valid steps (m1 is |(3, -6.5)| = 7.2 away).
  np.testing.assert_array_equal(c["map_agent"], [3] * 18 + [2] * 18 + [1] * 10)
  # agent_agent (7 m): a0 <- a1 (6) and a2 (6.5) while a2 is valid (10 steps), then a1 only (8 steps;
  # a2's zeros sit on a0 but are invalid); a1 <- a0 (a2 is 8.8 away); a2 <- a0. The padded a3, 1.4 m
  # from a0, never counts, and nobody counts itself.
  np.testing.assert_array_equal(c["agent_agent"], [2] * 10 + [1] * 8 + [1] * 18 + [1] * 10)


def test_max_targets_subsamples_evenly():
  c = nb.neighbour_counts(_scene(), RADII, max_targets=2)
  np.testing.assert_array_equal(c["map_map"], [2, 0])  # valid tokens 0 and 4 of 5 (m0, m5)
  np.testing.assert_array_equal(c["map_agent"], [3, 1])  # targets 0 and 45 of 46: a0 step 5, a2 step 50
  np.testing.assert_array_equal(c["agent_agent"], [2, 1])


def test_summarize_binds_fraction_and_percentiles_are_exact():
  c = nb.neighbour_counts(_scene(), RADII)
  s = nb.summarize({g: [c[g]] for g in nb.GRAPHS}, {"map_map": 1, "map_agent": 2, "agent_agent": 2})
  # map_agent: 10 ones, 18 twos, 18 threes; cap 2 binds for the 18 threes. p50: the cdf reaches
  # 23 of 46 at 2 (10, 28, 46); p99 needs 45.54 targets: 3.
  assert s["map_agent"] == {"targets": 46, "p50": 2, "p99": 3, "max": 3, "cap": 2, "binds": 18 / 46}
  assert s["map_map"]["binds"] == 3 / 5  # three tokens with 2 sources over cap 1
  assert s["agent_agent"]["binds"] == 0.0 and s["agent_agent"]["max"] == 2


def test_histograms_add_and_summarize_like_the_counts():
  assert nb.histogram(np.array([0, 2, 2])) == [1, 0, 2]
  assert nb.add_histograms({"a": [1, 0, 2]}, {"a": [0, 1], "b": [3]}) == {"a": [1, 1, 2], "b": [3]}
  h = nb.histogram(np.array([0, 1, 1, 5]))
  assert nb.histogram_summary(h, 1) == {"targets": 4, "p50": 1, "p99": 5, "max": 5, "cap": 1, "binds": 0.25}
  assert nb.histogram_summary([], 4)["targets"] == 0


def test_scene_histograms_cover_every_preset_radius():
  graphs = {"p": {"map_map": (5.0, 1), "map_agent": (5.0, 2), "agent_agent": (7.0, 2)},
            "q": {"map_map": (5.0, 1), "map_agent": (2.0, 2), "agent_agent": (7.0, 2)}}
  h = nb.scene_histograms(_scene(), graphs)
  assert sorted(h) == ["agent_agent@7", "map_agent@2", "map_agent@5", "map_map@5"]
  assert h["map_agent@5"] == [0, 10, 18, 18]
  assert h["map_agent@2"] == [28, 18]  # only a0 has a token (m0 at 0 m) within 2 m
  t = nb.preset_table(h, graphs)
  assert t["p"]["map_agent"]["binds"] == 18 / 46 and t["q"]["map_agent"]["binds"] == 0.0
  assert t["q"]["map_agent"]["radius"] == 2.0


def test_dataset_stats_prints_the_neighbour_section(tmp_path, capsys):
  from decompgail_jax.cli import dataset_stats, make_synthetic
  from decompgail_jax.data import preprocess, scenario as scn
  from decompgail_jax.data.config import womd_data_config

  out = tmp_path / "syn"
  assert make_synthetic.main(["--output", str(out), "--num-scenarios", "2", "--seed", "4", "--workers", "1",
                              "--quiet"]) == 0
  capsys.readouterr()
  js = tmp_path / "st.json"
  assert dataset_stats.main([str(out), "--quiet", "--neighbours-json", str(js)]) == 0
  text = capsys.readouterr().out
  assert "neighbours within radius per target, 2 scenes (0 did not fit" in text
  for preset in ("nano", "mini", "tiny"):
    for g in nb.GRAPHS:
      assert any(line.split()[:2] == [preset, g] and "binds" in line for line in text.splitlines()), (preset, g)
  # The printed table is the counts of the scenes build_scene makes at WOMD's maxima.
  st = json.loads(js.read_text())
  counts = {g: [] for g in nb.GRAPHS}
  for path in sorted(out.glob("*.tfrecord*")):
    for _, sc in scn.read_scenarios(str(path)):
      c = nb.neighbour_counts(preprocess.build_scene(sc, womd_data_config())[0], nb.Radii(10.0, 30.0, 60.0))
      for g in nb.GRAPHS:
        counts[g].append(c[g])
  caps = {g: st["table"]["tiny"][g]["cap"] for g in nb.GRAPHS}
  want = nb.summarize(counts, caps)
  for g in nb.GRAPHS:
    got = dict(st["table"]["tiny"][g])
    assert got.pop("radius") == {"map_map": 10.0, "map_agent": 30.0, "agent_agent": 60.0}[g]
    assert got == want[g] and got["targets"] > 0


def test_tiled_synthetic_scenes_extend_world_zero_without_id_clashes():
  from waymo_open_dataset.protos import scenario_pb2

  from decompgail_jax.data.synthetic import generate
  from decompgail_jax.errors import UserError

  one, two = (scenario_pb2.Scenario.FromString(generate.generate_scenario(7, 1, tiles=t)) for t in (1, 2))
  ids1, ids2 = [f.id for f in one.map_features], [f.id for f in two.map_features]
  # World 0's features (same network; ids and frame are drawn later from its stream), then tile 1's.
  assert sum(i < generate._TILE_ID_STRIDE for i in ids2) == len(ids1) and len(set(ids2)) == len(ids2) > len(ids1)
  assert len(two.tracks) > len(one.tracks) and two.scenario_id == one.scenario_id
  with pytest.raises(UserError, match="--tiles"):
    generate.generate_scenario(7, 1, tiles=len(generate._TILE_CELLS) + 1)
