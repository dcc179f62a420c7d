"""The Figure 3 stability plot from JSONL logs."""
import json

import imageio.v3 as iio
import numpy as np
import pytest

from decompgail_jax.errors import UserError
from decompgail_jax.viz import figures


def _log(path, spread, n=12):
  with open(path, "w") as f:
    for i in range(n):
      rec = {"step": 10 * i, "disc/policy_score_mean": 0.5 - spread * i / n, "disc/policy_score_std": spread}
      if i % 4 == 0:
        rec["eval/metametric"] = 0.7 + 0.001 * i
      f.write(json.dumps(rec) + "\n")
    f.write("\n")
  return str(path)


def test_series_reads_sparse_keys(tmp_path):
  recs = figures.read_jsonl(_log(tmp_path / "a.jsonl", 0.1))
  x, y = figures.series(recs, "eval/metametric")
  np.testing.assert_array_equal(x, [0, 40, 80])                     # every 4th record, step = 10 * i
  np.testing.assert_allclose(y, [0.7, 0.704, 0.708])
  x, _ = figures.series([{"k": 1.0}, {"k": float("nan")}, {"k": 2.0}], "k")
  np.testing.assert_array_equal(x, [0, 2])                           # no step key: the record index; NaN dropped


def test_stability_figure_written(tmp_path):
  logs = {"DecompGAIL": _log(tmp_path / "d.jsonl", 0.02), "PS-GAIL (5)": _log(tmp_path / "p.jsonl", 0.2),
          "in memory": [{"step": 0, "disc/policy_score_mean": 0.5}]}
  out = tmp_path / "fig" / "stability.png"
  assert figures.stability_figure(logs, out, dpi=50) == str(out)
  img = iio.imread(out)
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert img.shape[:2] == (200, 550)                                 # 11 x 4 inches at 50 dpi


def test_stability_figure_wrong_keys(tmp_path):
  with pytest.raises(UserError, match="check the log keys"):
    figures.stability_figure({"a": _log(tmp_path / "a.jsonl", 0.1)}, tmp_path / "x.png", score_mean_key="nope",
                             metric_key="nope2")
  bad = tmp_path / "bad.jsonl"
  bad.write_text('{"step": 0}\n{oops\n')
  with pytest.raises(UserError, match="bad.jsonl line 2"):
    figures.read_jsonl(bad)


def test_stability_figure_without_evaluations_says_so(tmp_path):
  # Fine-tunes run with gail.eval_every=0 (bin/demo --quick) log no meta-metric: the right panel
  # carries a note instead of blank axes, and differs from a figure that has the curve.
  recs = [{"step": i, "disc/policy_score_mean": 0.4, "disc/policy_score_std": 0.05} for i in range(1, 4)]
  empty, full = tmp_path / "empty.png", tmp_path / "full.png"
  figures.stability_figure({"a": recs}, empty, dpi=50)
  figures.stability_figure({"a": [dict(r, **{"eval/metametric": 0.6}) for r in recs]}, full, dpi=50)
  right = lambda p: np.asarray(iio.imread(p))[40:160, 330:520, :3].astype(int)
  note = right(empty)
  assert (note < 200).any(), "the empty panel shows no note"
  assert not np.array_equal(note, right(full))


def test_learning_curve_figure(tmp_path):
  from decompgail_jax.viz.learning_curve import learning_curve_figure
  recs = [{"step": s, "loss": 7.0 - s / 100, "accuracy": s / 1000} for s in range(25, 401, 25)]
  recs += [{"step": s, "val_loss": 6.5 - s / 120, "val_accuracy": s / 1200} for s in (200, 400)]
  buckets = lambda m: {"realism_meta_metric": m, "min_ade": 10 * (1 - m), "simulated_collision_rate": 0.5 - m / 2}
  out = learning_curve_figure(recs, {200: buckets(0.6), 400: buckets(0.7)}, tmp_path / "curve.png",
                              baselines={"Stand-still": buckets(0.78)})
  img = iio.imread(out)
  assert img.ndim == 3 and img.shape[1] > 3 * img.shape[0] // 2  # three panels side by side
  assert not list(tmp_path.glob(".tmp-*"))  # written atomically
  with pytest.raises(UserError, match="no records"):
    learning_curve_figure([], {}, tmp_path / "empty.png")
