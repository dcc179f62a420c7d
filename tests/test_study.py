"""bin/study: the plan's order, the claims' margins, the report from committed results, and (slow) one
real fine-tune of the smoke study into a tmp git repository, committed and then skipped on rerun."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from decompgail_jax.configlib import load_config
from decompgail_jax.errors import UserError
from decompgail_jax.study import report, runner
from decompgail_jax.viz.tables import parse_markdown_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cfg(*overrides):
  return load_config(os.path.join(ROOT, "configs/study.py"), list(overrides))


def test_plan_main_seeds_first_then_ablations():
  runs = runner.plan(_cfg())
  assert len(runs) == 3 * 5 + 5
  assert [(r.method, r.seed) for r in runs[:6]] == [("DecompGAIL", 0), ("PS-GAIL (5)", 0), ("PS-GAIL (all)", 0),
                                                    ("CAT-K CLSFT", 0), ("DecompGAIL (CLSFT init)", 0),
                                                    ("DecompGAIL", 1)]
  assert all(not r.ablation for r in runs[:15]) and all(r.ablation for r in runs[15:])
  assert len({r.slug for r in runs}) == len(runs)
  assert runs[15].spec == "configs/decompgail.py:no_scene" and runs[15].slug == "w_o_scene_seed0"
  assert runs[4].slug == "decompgail_clsft_init_seed0" and runs[3].slug == "cat_k_clsft_seed0"
  with pytest.raises(UserError, match="not in methods"):
    runner.plan(_cfg("main_methods=['DecompGAIL', 'GAIL']"))
  with pytest.raises(UserError, match=r"\['CLSFT'\] in clsft_methods / init_from but not in methods"):
    runner.plan(_cfg("clsft_methods=['CLSFT']"))


def test_clsft_runs_train_the_bc_policy_and_feed_decompgail(monkeypatch):
  """CAT-K CLSFT is a BC-trainer run from the shipped BC; DecompGAIL (CLSFT init) fine-tunes the same
  seed's CLSFT policy at its last checkpoint, training (or resuming) that run first."""
  calls = []
  monkeypatch.setattr(runner.pl, "train_clsft", lambda c, m, spec, seed, init: (
      calls.append(("clsft", m, spec, seed, init)) or (f"work/{m}/{seed}", "clsft params")))
  monkeypatch.setattr(runner.pl, "train_gail", lambda c, m, spec, seed, init, extra=(): (
      calls.append(("gail", m, spec, seed, init, list(extra))) or (f"work/{m}/{seed}", "gail params")))
  study = object.__new__(runner.Study)
  study.cfg, study.bc_dir = _cfg(), "assets/bc"
  assert study.train("CAT-K CLSFT", 1) == ("work/CAT-K CLSFT/1", "clsft params")
  assert study.train("DecompGAIL (CLSFT init)", 2) == ("work/DecompGAIL (CLSFT init)/2", "gail params")
  assert study.train("PS-GAIL (5)", 0)[1] == "gail params"
  assert calls == [("clsft", "CAT-K CLSFT", "configs/clsft.py", 1, "assets/bc"),
                   ("clsft", "CAT-K CLSFT", "configs/clsft.py", 2, "assets/bc"),
                   ("gail", "DecompGAIL (CLSFT init)", "configs/decompgail.py", 2, "work/CAT-K CLSFT/2",
                    ["gail.init_step=latest"]),
                   ("gail", "PS-GAIL (5)", "configs/ps_gail.py:k5", 0, "assets/bc", [])]


def test_an_interrupted_run_resumes_first(tmp_path, monkeypatch):
  """run_all: unfinished runs in plan order, except that one with checkpoints (interrupted) goes first."""
  cfg = _cfg(f"workdir={tmp_path / 'work'}", f"out_dir={tmp_path / 'docs'}", "ablations=[]", "main_seeds=[0, 1]")
  from decompgail_jax.demo import pipeline as pl
  os.makedirs(os.path.join(pl.run_workdir(cfg, "PS-GAIL (5)", 1), "checkpoints"))
  os.makedirs(os.path.join(runner.run_dir(cfg, "decompgail_seed0")))
  open(os.path.join(runner.run_dir(cfg, "decompgail_seed0"), "run.json"), "w").close()  # done
  order = []

  class FakeStudy:
    def __init__(self, cfg):
      pass

    def baselines(self):
      pass

    def fine_tune(self, run, argv):
      order.append((run.method, run.seed))
      return []
  monkeypatch.setattr(runner, "Study", FakeStudy)
  runner.run_all(cfg, [], max_runs=3)
  assert order == [("PS-GAIL (5)", 1), ("PS-GAIL (5)", 0), ("PS-GAIL (all)", 0)]
  # --only: that method's unfinished runs, seed by seed
  order.clear()
  runner.run_all(cfg, [], only=["CAT-K CLSFT"])
  assert order == [("CAT-K CLSFT", 0), ("CAT-K CLSFT", 1)]
  with pytest.raises(UserError, match=r"--only \['CLSFT'\]: not a method of the plan"):
    runner.run_all(cfg, [], only=["CLSFT"])


@pytest.mark.parametrize("variant", ["", ":smoke"])
def test_clsft_config_restores_the_study_bc_and_fine_tunes_it(variant):
  """The CLSFT run's model and data sizes are the BC's (its params restore), its own settings the study's."""
  from decompgail_jax.demo import pipeline as pl
  from decompgail_jax.models.presets import ModelConfig
  cfg = _cfg() if not variant else load_config(os.path.join(ROOT, "configs/study.py") + variant)
  c, b = pl.clsft_config(cfg, cfg.methods["CAT-K CLSFT"], 3, "some/bc"), pl.bc_config(cfg)
  assert ModelConfig.from_config(c.model) == ModelConfig.from_config(b.model)
  assert {k: c.data[k] for k in ("max_agents", "max_map_tokens")} == {k: b.data[k] for k in ("max_agents", "max_map_tokens")}
  assert c.tokens.to_dict() == b.tokens.to_dict()
  t = c.train
  assert (t.num_steps, t.seed, t.init_checkpoint, t.closed_loop_k) == (int(cfg.clsft_steps), 3, "some/bc", 32)
  assert t.train_cache.startswith(str(cfg.cache_root)) and t.checkpoint_every <= t.num_steps


def _ev(meta, coll=0.7, minade=2.0):
  return {"buckets": {"realism_meta_metric": meta, "kinematic_metrics": 0.6, "interactive_metrics": 0.6,
                      "map_based_metrics": 0.7, "min_ade": minade},
          "aggregate": {"collision_indication_likelihood": coll, "offroad_indication_likelihood": 0.7}}


def test_compare_margin_is_twice_the_larger_spread():
  a, b = [_ev(0.80), _ev(0.82), _ev(0.84)], [_ev(0.70), _ev(0.70)]
  assert "supported" in report.compare("a > b", a, b) and "NOT" not in report.compare("a > b", a, b)
  # spread of a: std(0.80, 0.82, 0.84) = 0.0163 -> margin 0.0327; a gap of 0.02 is within it
  line = report.compare("a > b", a, [_ev(0.80)])
  assert "not distinguishable" in line and "margin 0.0327" in line
  assert "NOT supported" in report.compare("b > a", b, a)
  # one run each side: no spread, the floor (demo.report.MIN_GAP) decides, and the line says so
  assert "one run each side" in report.compare("x", [_ev(0.71)], [_ev(0.70)])
  assert "collision likelihood 0.9000" in report.compare("c", [_ev(0.7, coll=0.9)], [_ev(0.7, coll=0.6)],
                                                        report.COLLISION, "collision likelihood")
  # a fine-tune needs its own seed spread: one seed against BC's rollout-seed spread is no verdict
  line = report.compare("one seed", [_ev(0.80)], [_ev(0.70), _ev(0.70)], min_a=2)
  assert "not testable yet (DecompGAIL needs >= 2 seeds, has 1" in line and "supported" not in line
  assert "PS needs >= 2 seeds, has 1" in report.compare("x", a, [_ev(0.7)], b_name="PS", min_a=2, min_b=2)


def _write_results(out, methods):
  def dump(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
      json.dump(obj, f)
  for kind, m in (("log_replay", 0.90), ("stand_still", 0.77)):
    dump(os.path.join(out, "baselines", f"{kind}.json"), _ev(m))
  for s, m in ((17, 0.740), (18, 0.742), (19, 0.738)):
    dump(os.path.join(out, "runs", "bc", f"eval_seed{s}.json"), _ev(m, coll=0.80))
  for method, seeds in methods.items():
    for seed, meta in seeds.items():
      d = os.path.join(out, "runs", f"{runner.Run(method, seed, '', False).slug}")
      dump(os.path.join(d, "eval.json"), _ev(meta, coll=meta))
      dump(os.path.join(d, "run.json"), {"method": method, "seed": seed})
      with open(os.path.join(d, "metrics.jsonl"), "w") as f:
        for it in range(1, 11):
          if method == "CAT-K CLSFT":  # a BC-trainer log: no discriminator, no closed-loop curve
            f.write(json.dumps({"step": it, "loss": 2.0, "val_loss": 2.1}) + "\n")
            continue
          rec = {"step": it, "disc/policy_score_mean": 0.4, "disc/policy_score_std": 0.1 if method == "DecompGAIL" else 0.3}
          if it % 5 == 0:
            rec.update({"eval/realism_meta_metric": meta - 0.01 / it, "eval/metametric": meta - 0.01 / it,
                        "eval/simulated_collision_rate": 0.1})
          f.write(json.dumps(rec) + "\n")


def test_report_tables_claims_and_figures(tmp_path):
  out = str(tmp_path / "study")
  _write_results(out, {"DecompGAIL": {0: 0.80, 1: 0.81, 2: 0.79}, "PS-GAIL (5)": {0: 0.745, 1: 0.75, 2: 0.74},
                       "w/o social": {0: 0.797}})
  cfg = _cfg(f"out_dir={out}")
  paths = report.write_report(out, cfg, total_runs=14)
  text = open(paths[0]).read()
  rows = parse_markdown_table(text)
  assert rows["BC (3 rollout seeds)"][0] == "0.7400 ± 0.0016"
  assert rows["DecompGAIL (3 seeds)"][0] == "**0.8000 ± 0.0082**"
  assert rows["w/o social (1 seed)"][0] == "0.7970"
  assert "7 of 14 fine-tunes done" in text
  claims = text[text.index("## What the numbers support"):]
  line = lambda key: next(l for l in claims.splitlines() if key in l)
  assert "supported" in line("DecompGAIL above BC on the meta-metric") and "gap +0.0600" in line("DecompGAIL above BC on the meta")
  assert line("above PS-GAIL (5)").split(": ")[1] == "supported"
  assert "not distinguishable" in line("above w/o social")  # 0.003 < 2 x 0.0082
  assert line("spread than PS-GAIL (5)").split(": ")[1] == "supported"  # 0.1 vs 0.3, no seed spread
  one = str(tmp_path / "one")
  _write_results(one, {"DecompGAIL": {0: 0.80}, "PS-GAIL (5)": {0: 0.745}})
  text = open(report.write_report(one, _cfg(f"out_dir={one}"), total_runs=14)[0]).read()
  claims = text[text.index("## What the numbers support"):]
  assert "supported" not in claims.replace("not testable", "") and claims.count("not testable yet") == 4
  for p in paths[1:]:
    with open(p, "rb") as f:
      assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  assert {os.path.basename(p) for p in paths[1:]} == {"curves.png", "stability.png"}
  # CAT-K's closed-loop SFT: a row and claims, no curves; DecompGAIL from it is judged against it
  ck = str(tmp_path / "clsft")
  _write_results(ck, {"DecompGAIL": {0: 0.80, 1: 0.81}, "CAT-K CLSFT": {0: 0.73, 1: 0.735},
                      "DecompGAIL (CLSFT init)": {0: 0.76, 1: 0.80}})
  text = open(report.write_report(ck, _cfg(f"out_dir={ck}"), total_runs=20)[0]).read()
  rows = parse_markdown_table(text)
  assert rows["CAT-K CLSFT (2 seeds)"][0] == "0.7325 ± 0.0025"
  assert "CAT-K's closed-loop SFT (`bin/train_clsft`" in text and "150 updates" in text
  claims = text[text.index("## What the numbers support"):]
  assert "supported" in line("DecompGAIL above CAT-K CLSFT (paper Q1)") and "above DecompGAIL (CLSFT" not in claims
  ft = next(l for l in claims.splitlines() if "DecompGAIL (CLSFT init) above CAT-K CLSFT" in l)
  assert ft.split(": ")[1] == "supported" and "gap +0.0475, margin 0.0400" in ft  # 2 x std(0.76, 0.80)
  # CLSFT alone (its runs land first): a row, and no curves or stability figure to draw
  only = str(tmp_path / "only")
  _write_results(only, {"CAT-K CLSFT": {0: 0.73}})
  paths = report.write_report(only, _cfg(f"out_dir={only}"), total_runs=20)
  assert len(paths) == 1 and "CAT-K CLSFT (1 seed)" in parse_markdown_table(open(paths[0]).read())
  x, mu, sd = report._mean_curve([l for _, _, l in report.load_results(out)["runs"]["DecompGAIL"]],
                                 "eval/realism_meta_metric")
  np.testing.assert_allclose(x, [5, 10])
  np.testing.assert_allclose(mu, [0.80 - 0.002, 0.80 - 0.001], atol=1e-9)


@pytest.mark.slow
def test_smoke_study_commits_each_run_and_resumes(tmp_path):
  subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
  for k, v in (("user.email", "t@t"), ("user.name", "t")):
    subprocess.run(["git", "-C", str(tmp_path), "config", k, v], check=True)
  args = ["--config", "configs/study.py:smoke", f"workdir={tmp_path / 'work'}", f"out_dir={tmp_path / 'docs'}",
          f"data_root={tmp_path / 'syn'}", f"cache_root={tmp_path / 'cache'}", "main_methods=['DecompGAIL']",
          "main_seeds=[0]", "ablations=[]", "--commit"]
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu", DECOMPGAIL_PROG="study", PYTHONPATH=ROOT)
  cmd = [sys.executable, "-m", "decompgail_jax.cli.study", *args]
  first = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
  assert first.returncode == 0, first.stderr[-3000:]
  docs = tmp_path / "docs"
  run = docs / "runs" / "decompgail_seed0"
  meta = json.loads((run / "run.json").read_text())
  assert meta["method"] == "DecompGAIL" and meta["iterations"] == 2 and meta["train_s"] > 0
  ev = json.loads((run / "eval.json").read_text())
  assert ev["demo"]["top_k"] == 5 and len(ev["demo"]["scenario_ids"]) == 2
  logged = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in logged if "eval/realism_meta_metric" in r] == [1, 2]
  log = subprocess.run(["git", "-C", str(tmp_path), "log", "--format=%s"], capture_output=True, text=True).stdout
  assert "study: DecompGAIL seed 0 (2 iterations) finished" in log and "study: baselines and BC evaluated" in log
  tracked = subprocess.run(["git", "-C", str(tmp_path), "ls-files"], capture_output=True, text=True).stdout
  assert "docs/runs/decompgail_seed0/eval.json" in tracked and "docs/README.md" in tracked
  assert "docs/figures/reward.png" in tracked
  assert "DecompGAIL (1 seed)" in (docs / "README.md").read_text()
  # Rerun: nothing left to train; the run's files are untouched.
  before = (run / "eval.json").read_bytes()
  second = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert second.returncode == 0, second.stderr[-3000:]
  assert "1 of 1 runs done; 0 to go" in second.stderr
  assert (run / "eval.json").read_bytes() == before
