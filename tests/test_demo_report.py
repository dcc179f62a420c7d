"""The demo report: every section is written and the claims follow the numbers (not hard-coded)."""

import math

from decompgail_jax.demo import report
from decompgail_jax.viz.tables import parse_markdown_table


def _ev(meta, coll=0.9):
  return {"aggregate": {"metametric": meta, "collision_indication_likelihood": coll, "offroad_indication_likelihood": 0.9,
                        "min_average_displacement_error": 1.0},
          "buckets": {"realism_meta_metric": meta, "kinematic_metrics": 0.5, "interactive_metrics": 0.8,
                      "map_based_metrics": 0.9, "min_ade": 1.0}}


def _log(std):
  return [{"step": i, "disc/policy_score_mean": 0.5, "disc/policy_score_std": std, "eval/metametric": 0.7} for i in range(4)]


def test_report_sections_and_claims(tmp_path):
  path = str(tmp_path / "report.md")
  report.write_report(path, baselines={"Log replay": _ev(0.9)}, bc=_ev(0.70),
                      runs={"DecompGAIL": [_ev(0.75), _ev(0.76)], "PS-GAIL (all)": [_ev(0.70), _ev(0.701)],
                            "PS-GAIL (5)": [_ev(0.72), _ev(0.72)]},
                      logs={"DecompGAIL": _log(0.05), "PS-GAIL (all)": _log(0.2), "PS-GAIL (5)": _log(0.1)},
                      seeds=[0, 1], figures={"stability": str(tmp_path / "s.png"), "reward": str(tmp_path / "r.png"),
                                             "realism": str(tmp_path / "e.png")},
                      timings={"total": 12.0}, settings={"seeds": [0, 1]})
  text = open(path).read()
  for section in ("## Realism", "## Training stability", "## Per-agent rewards", "## Scene and interaction realism",
                  "## What the numbers support", "## Time on this machine"):
    assert section in text
  # DecompGAIL 0.755 vs BC 0.70: a gap of 0.055 beyond twice the seed std (0.005) -> supported.
  assert "Fine-tuning improves on BC (paper Table 2, 'w/o DecompGAIL')**: supported" in text
  assert "0.7550 ± 0.0050" in text
  # PS-GAIL (5) 0.72 vs (all) 0.7005: gap 0.0195 > 0.005 -> supported; variance 0.05 vs 0.2 -> supported.
  assert "neighbourhood grows (irrelevant interaction misguidance)**: supported" in text
  assert "Lower discriminator-score variance than PS-GAIL (all) (paper Figure 3)**: supported" in text


def test_small_gaps_are_called_noise():
  assert report.verdict(0.001).startswith("not distinguishable")
  assert report.verdict(-0.02) == "NOT supported"
  assert report.verdict(0.02, spread=0.02).startswith("not distinguishable")


def test_spread_claims_average_over_seed_logs(tmp_path):
  """With every seed's training log the spread claim uses their mean, not the first seed's alone."""
  kw = dict(baselines={"Log replay": _ev(0.9)}, bc=_ev(0.70),
            runs={"DecompGAIL": [_ev(0.75), _ev(0.76)], "PS-GAIL (5)": [_ev(0.72), _ev(0.72)]},
            logs={"DecompGAIL": _log(0.05), "PS-GAIL (5)": _log(0.1)}, seeds=[0, 1],
            figures={"stability": str(tmp_path / "s.png")}, timings={"total": 1.0}, settings={"seeds": [0, 1]})
  one = open(report.write_report(str(tmp_path / "a.md"), **kw)).read()
  assert "variance than PS-GAIL (5) (paper Figure 3)**: supported: mean policy-score std over the second half " \
         "of training 0.050 vs 0.100." in one
  seeds = {"DecompGAIL": [_log(0.05), _log(0.35)], "PS-GAIL (5)": [_log(0.1), _log(0.1)]}
  both = open(report.write_report(str(tmp_path / "b.md"), seed_logs=seeds, **kw)).read()
  assert "variance than PS-GAIL (5) (paper Figure 3)**: NOT supported: mean policy-score std over the second " \
         "half of training 0.200 vs 0.100 (mean over 2 seeds)." in both


def test_baseline_rows_in_order_with_finite_numbers(tmp_path):
  from decompgail_jax.demo import pipeline
  baselines = {label: _ev(m) for (_, label), m in zip(pipeline.BASELINES, (0.9, 0.85, 0.4, 0.5))}
  path = report.write_report(str(tmp_path / "r.md"), baselines=baselines, bc=_ev(0.70),
                             runs={"DecompGAIL": [_ev(0.75)]}, logs={"DecompGAIL": _log(0.05)}, seeds=[0],
                             figures={}, timings={"total": 1.0}, settings={})
  text = open(path).read()
  rows = parse_markdown_table(text)
  assert list(rows) == ["Log replay", "Tokenized log", "Stand-still", "Constant velocity", "BC (w/o DecompGAIL)",
                        "DecompGAIL"]
  assert [float(rows[n][0].strip("*")) for n in ("Tokenized log", "Stand-still")] == [0.85, 0.4]
  assert all(math.isfinite(float(c.strip("*"))) for r in rows.values() for c in r)  # float("–") would raise
  # every baseline is explained under the table, in the table's order
  notes = [text.index(f"- {n}: ") for n in baselines]
  assert notes == sorted(notes) and notes[0] > text.index("| Constant velocity |")


def test_stage_times_add_up_over_sittings(tmp_path, capsys):
  from decompgail_jax.demo import pipeline
  path = str(tmp_path / "w" / "stage_times.json")
  assert pipeline.stage_times(path, {"BC pretraining": 100.0, "total": 120.0}) == {
      "BC pretraining": (100.0, 100.0), "total": (120.0, 120.0)}
  # A resumed sitting: the rest of BC, then a fine-tune; a stage it did not run keeps its time.
  t = pipeline.stage_times(path, {"fine-tune DecompGAIL": 30.0, "total": 35.0})
  assert t == {"fine-tune DecompGAIL": (30.0, 30.0), "total": (155.0, 35.0), "BC pretraining": (100.0, 0.0)}
  report.write_report(str(tmp_path / "r.md"), baselines={}, bc=_ev(0.7), runs={}, logs={}, seeds=[0], figures={},
                      timings=t, settings={})
  text = open(tmp_path / "r.md").read()
  assert "- total: 155 s (this sitting 35 s)" in text and "- BC pretraining: 100 s (this sitting 0 s)" in text
  open(path, "w").write("{not json")
  assert pipeline.stage_times(path, {"total": 1.0}) == {"total": (1.0, 1.0)}
  assert "unreadable stage times" in capsys.readouterr().err
