"""bin/compare: the Table 2 layout, values from buckets / aggregate, missing fields, names, errors."""
import json

import pytest

from decompgail_jax.cli import compare
from decompgail_jax.cli.common import run
from decompgail_jax.viz import tables

FULL = {"scenarios": {"s0": {}}, "aggregate": {"metametric": 0.71, "collision_indication_likelihood": 0.9321,
                                               "offroad_indication_likelihood": 0.88888,
                                               "min_average_displacement_error": 2.5},
        "buckets": {"realism_meta_metric": 0.71234, "kinematic_metrics": 0.41, "interactive_metrics": 0.72,
                    "map_based_metrics": 0.83, "min_ade": 2.4}}
PARTIAL = {"aggregate": {"metametric": 0.75}, "buckets": {"min_ade": 1.9, "kinematic_metrics": "n/a"}}


def _write(tmp_path, name, obj):
  p = tmp_path / name
  p.write_text(json.dumps(obj))
  return str(p)


def _cli(argv, capsys):
  with pytest.raises(SystemExit) as e:
    run(compare.main, argv)
  out = capsys.readouterr()
  return e.value.code, out.out, out.err


def test_table_row_sources():
  row = tables.table_row(FULL)
  # buckets win over aggregate for the meta-metric and minADE; the likelihoods come from aggregate
  assert row == {"Metametric": 0.71234, "Kinematic": 0.41, "Interactive": 0.72, "Map-based": 0.83,
                 "Collision likelihood": 0.9321, "Offroad likelihood": 0.88888, "minADE": 2.4}
  row = tables.table_row(PARTIAL)
  assert row["Metametric"] == 0.75 and row["minADE"] == 1.9        # aggregate fallback; buckets.min_ade
  assert row["Kinematic"] is None and row["Interactive"] is None   # non-numeric and missing


def test_cli_table(tmp_path, capsys):
  a = _write(tmp_path, "bc.json", FULL)
  b = _write(tmp_path, "decomp.json", PARTIAL)
  out_md = tmp_path / "t" / "table.md"
  rc, out, err = _cli([a, b, "--markdown", str(out_md)], capsys)
  assert rc == 0, err
  lines = out.splitlines()
  assert lines[0] == ("| Model | Metametric ↑ | Kinematic ↑ | Interactive ↑ | Map-based ↑ | Collision likelihood ↑ "
                      "| Offroad likelihood ↑ | minADE ↓ |")
  # 0.71234 -> 0.7123; 0.88888 -> 0.8889; the better meta-metric (0.75) and the lower minADE (1.9) are bold
  assert lines[2] == "| bc | 0.7123 | 0.4100 | 0.7200 | 0.8300 | 0.9321 | 0.8889 | 2.4000 |"
  assert lines[3] == "| decomp | **0.7500** | – | – | – | – | – | **1.9000** |"
  assert out_md.read_text() == out


def test_cli_names_transpose_and_stem_collisions(tmp_path, capsys):
  (tmp_path / "x").mkdir()
  (tmp_path / "y").mkdir()
  a = _write(tmp_path / "x", "eval.json", FULL)
  b = _write(tmp_path / "y", "eval.json", FULL)
  assert tables.run_names([a, b]) == ["x/eval", "y/eval"]
  rc, out, _ = _cli([a, b, "--names", "BC,GAIL", "--transpose", "--digits", "2"], capsys)
  assert rc == 0
  lines = out.splitlines()
  assert lines[0] == "| Metric | BC | GAIL |"
  assert lines[2] == "| Metametric ↑ | **0.71** | **0.71** |"   # a tie: both bold
  assert lines[8] == "| minADE ↓ | **2.40** | **2.40** |"


def test_mean_std_row():
  e1 = {"buckets": {"realism_meta_metric": 0.70}}
  e2 = {"buckets": {"realism_meta_metric": 0.74}}
  row = tables.mean_std_row([e1, e2])
  assert row["Metametric"] == pytest.approx((0.72, 0.02))           # mean 0.72, population std 0.02
  assert row["Kinematic"] is None
  text = tables.markdown_table(["DecompGAIL"], [row])
  assert "| DecompGAIL | 0.7200 ± 0.0200 | – |" in text


@pytest.mark.parametrize("content, argv_extra, message", [
    ("{not json", [], "not valid JSON"),
    ("[1, 2]", [], "expected a JSON object"),
    (None, [], "evaluation JSON not found"),
    (json.dumps(FULL), ["--names", "a,b"], "--names gives 2 names for 1 runs"),
])
def test_cli_errors_one_line(tmp_path, capsys, content, argv_extra, message):
  p = tmp_path / "run.json"
  if content is not None:
    p.write_text(content)
  rc, _, err = _cli([str(p)] + argv_extra, capsys)
  assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
