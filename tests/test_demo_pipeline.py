"""bin/demo end to end at the smallest sizes (configs/demo.py:smoke; issue #8): synthetic splits,
caches, the four baselines, BC, the three fine-tunes from the same BC checkpoint, their evaluations and
runs/demo/report.md with every section, into a tmp folder (never the repository's data/ or runs/).

The study runs twice in a subprocess with one CPU device (tests/conftest.py gives this process 8
fake ones): once cold, once more to check that the second run reuses every stage. A
JAX_COMPILATION_CACHE_DIR set in the environment is honoured (a warm cache makes reruns faster).
"""
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from decompgail_jax.viz.tables import parse_markdown_table

pytestmark = pytest.mark.slow  # about 5-10 min on 2 busy CPU cores, XLA compilation mostly

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
METHODS = {"DecompGAIL": "decompgail", "PS-GAIL (all)": "ps_gail_all", "PS-GAIL (5)": "ps_gail_5"}
BASELINES = ["Log replay", "Tokenized log", "Stand-still", "Constant velocity"]
ROWS = [*BASELINES, "BC (w/o DecompGAIL)", *METHODS]
EVALS = ["log_replay", "tokenized_log", "stand_still", "constant_velocity", "bc"] + \
    [f"{slug}_seed0" for slug in METHODS.values()]
SECTIONS = ["## Settings", "## Realism on the synthetic validation split (paper Table 2 layout)",
            "## Training stability (paper Figure 3 layout)",
            "## Per-agent rewards in a DecompGAIL rollout (paper Figure 5 layout)",
            "## Scene and interaction realism around the ego (paper Figures 6-7 layout)",
            "## What the numbers support", "## Time on this machine"]
# Runs the CLI as bin/demo does, and fails if anything imported TensorFlow.
# Every XLA compile is printed as "compiled: <jit name> in <thread>" (compile_ahead's test below).
DRIVER = """import sys, threading
import jax
from decompgail_jax.cli import demo
def seen(event, duration, fun_name=None, **kw):
  if event == "/jax/core/compile/backend_compile_duration":
    print(f"compiled: {fun_name} in {threading.current_thread().name}", file=sys.stderr, flush=True)
jax.monitoring.register_event_duration_secs_listener(seen)
try:
  demo.run(demo.main, sys.argv[1:])
finally:
  if "tensorflow" in sys.modules:
    print("demo: error: TensorFlow was imported", file=sys.stderr)
    sys.exit(3)
"""


def _run_demo(root, log_name: str) -> str:
  args = ["--config", "configs/demo.py:smoke", f"workdir={root / 'run'}", f"data_root={root / 'synthetic'}",
          f"cache_root={root / 'cache'}"]
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu", DECOMPGAIL_PROG="demo", PYTHONPATH=ROOT)
  log_path = root / log_name
  with open(log_path, "w") as log:
    proc = subprocess.run([sys.executable, "-c", DRIVER, *args], cwd=ROOT, env=env, stdout=log,
                          stderr=subprocess.STDOUT, timeout=1800)
  text = log_path.read_text()
  assert proc.returncode == 0, f"bin/demo failed (rc {proc.returncode}):\n{text[-6000:]}"
  return text


def _mtimes(root) -> dict:
  """mtime of every file the second run must not rewrite: data, caches, checkpoints, evaluations."""
  out = {}
  for dirpath, _, files in os.walk(root):
    rel = os.path.relpath(dirpath, root)
    keep = (rel.startswith("synthetic") or rel.startswith("cache") or f"{os.sep}checkpoints" in rel
            or rel == os.path.join("run", "eval"))
    for f in files:
      if (keep and not f.endswith("manifest.json")) or f.startswith("decompgail_scores"):
        p = os.path.join(dirpath, f)
        out[os.path.relpath(p, root)] = os.stat(p).st_mtime_ns
  return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
  root = tmp_path_factory.mktemp("demo")
  first = _run_demo(root, "first.log")
  before = _mtimes(root)
  report_mtime = os.stat(root / "run" / "report.md").st_mtime_ns
  second = _run_demo(root, "second.log")
  return dict(root=root, run=root / "run", first=first, second=second, before=before, after=_mtimes(root),
              report=(root / "run" / "report.md").read_text(), report_mtime=report_mtime)


AHEAD = {"jit(rollout_program)": 1, "jit(collect_stage)": 1, "jit(policy_stage)": 1, "jit(disc_stage)": 2}


def test_programs_compiled_ahead_compile_once_in_the_background(demo):
  # configs/demo.py: compile_ahead. The evaluations' rollouts and the fine-tunes' stages (collect and
  # policy shared by the three methods, one discriminator stage for DecompGAIL and one for both
  # PS-GAIL variants, disc_runtime_k) compile in the background thread only:
  # their first calls in the study find them compiled, and the figures' scores (`gail.score_batch`,
  # DecompGAIL's collect and discriminator stages) compile nothing more.
  seen = re.findall(r"compiled: (\S+) in (\S+)$", demo["first"], re.M)  # after any progress bar
  for name, count in AHEAD.items():
    threads = [t for n, t in seen if n == name]
    assert len(threads) == count and all(t.startswith("compile-ahead") for t in threads), (name, threads)
  assert "discriminator scores of 1 DecompGAIL rollouts" in demo["first"]


def test_report_has_every_section(demo):
  text = demo["report"]
  pos = [text.find(s) for s in SECTIONS]
  assert all(p >= 0 for p in pos), [s for s, p in zip(SECTIONS, pos) if p < 0]
  assert pos == sorted(pos)
  assert "2 rollouts per scene" in text and "configs/demo.py:smoke" in text


def test_table_has_a_row_per_model_matching_the_evaluations(demo):
  rows = parse_markdown_table(demo["report"])
  assert list(rows)[:5] == ROWS[:5] and sorted(rows) == sorted(ROWS)
  header = next(l for l in demo["report"].splitlines() if l.startswith("| Model"))
  assert "Metametric" in header and "minADE" in header
  for name, cells in rows.items():
    assert len(cells) == 7, (name, cells)
    values = [float(c.strip("*")) for c in cells]
    assert all(math.isfinite(v) for v in values), (name, cells)
  for name, slug in [("Log replay", "log_replay"), ("Tokenized log", "tokenized_log"), ("Stand-still", "stand_still"),
                     ("BC (w/o DecompGAIL)", "bc")] + \
                    [(m, f"{s}_seed0") for m, s in METHODS.items()]:
    ev = json.loads((demo["run"] / "eval" / f"{slug}.json").read_text())
    assert float(rows[name][0].strip("*")) == pytest.approx(ev["buckets"]["realism_meta_metric"], abs=5e-5)


def test_evaluations_hold_metametrics_in_0_1(demo):
  for name in EVALS:
    ev = json.loads((demo["run"] / "eval" / f"{name}.json").read_text())
    b = ev["buckets"]
    for k in ("realism_meta_metric", "kinematic_metrics", "interactive_metrics", "map_based_metrics"):
      assert math.isfinite(b[k]) and 0.0 <= b[k] <= 1.0, (name, k, b[k])
    assert ev["aggregate"]["metametric"] == pytest.approx(b["realism_meta_metric"], abs=1e-6)
    assert len(ev["scenarios"]) == 2 and ev["demo"]["num_rollouts"] == 2
  lr = json.loads((demo["run"] / "eval" / "log_replay.json").read_text())["buckets"]
  assert lr["min_ade"] == pytest.approx(0.0, abs=1e-4)  # log replay reproduces the log
  tl = json.loads((demo["run"] / "eval" / "tokenized_log.json").read_text())["buckets"]
  ss = json.loads((demo["run"] / "eval" / "stand_still.json").read_text())["buckets"]
  # the tokenized log is the log within tokenization error (it was 21 m when ended tracks jumped to (0, 0)),
  # far closer than an agent that never moves
  assert 0.0 < tl["min_ade"] < 0.5 and ss["min_ade"] > 2 * tl["min_ade"], (tl["min_ade"], ss["min_ade"])


def test_every_linked_image_is_a_real_png(demo):
  import imageio.v3 as iio
  links = re.findall(r"!\[([^\]]*)\]\(([^)]+)\)", demo["report"])
  assert [alt for alt, _ in links] == ["stability", "rewards", "realism"]
  for alt, rel in links:
    path = demo["run"] / rel
    assert path.is_file(), rel
    assert path.read_bytes()[:8] == PNG_SIGNATURE, rel
    img = np.asarray(iio.imread(path))
    assert img.ndim == 3 and img.shape[0] >= 200 and img.shape[1] >= 400 and img.shape[2] in (3, 4), (rel, img.shape)
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std() > 10 and len(np.unique(rgb[::37], axis=0)) > 50, f"{rel}: a blank image"


def test_stability_logs_have_the_discriminator_scores(demo):
  for slug in METHODS.values():
    rows = [json.loads(l) for l in (demo["run"] / slug / "seed0" / "metrics.jsonl").read_text().splitlines()]
    scored = [r for r in rows if "disc/policy_score_std" in r]
    assert [r["step"] for r in scored] == [1, 2]
    assert all(math.isfinite(r["disc/policy_score_mean"]) and r["disc/policy_score_std"] >= 0 for r in scored)


def test_claims_paragraph_names_every_claim_and_the_seeds(demo):
  text = demo["report"]
  claims = text[text.index("## What the numbers support"):text.index("## Time on this machine")]
  for claim in ("Fine-tuning improves on BC", "DecompGAIL beats PS-GAIL (all)", "DecompGAIL beats PS-GAIL (5)",
                "Lower discriminator-score variance than PS-GAIL (all)",
                "Lower discriminator-score variance than PS-GAIL (5)", "PS-GAIL degrades as the neighbourhood grows",
                "**Scale**"):
    assert claim in claims, claim
  assert "mean over 1 seed [0]" in claims
  verdicts = re.findall(r"\*\*: (supported|NOT supported|not distinguishable)", claims)
  assert len(verdicts) == 6, claims
  assert "- seeds: [0]" in text


def test_second_run_reuses_every_stage(demo):
  before, after = demo["before"], demo["after"]
  assert any(k.startswith("synthetic") for k in before) and any(k.startswith("cache") for k in before)
  assert sum("checkpoints" in k for k in before) >= 4
  assert sum(k.startswith(os.path.join("run", "eval")) for k in before) == len(EVALS)
  assert before == after, sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
  log = demo["second"]
  assert "synthetic test:" not in log and "synthetic train:" not in log  # no split regenerated
  for name in EVALS:
    assert f"{name}.json: reused" in log
  assert "decompgail_scores.npz: reused" in log and "BC nano: 2 updates, already done" in log
  assert " in compile-ahead" not in log  # a finished demo compiles nothing ahead (pipeline.compile_ahead)
  assert os.stat(demo["run"] / "report.md").st_mtime_ns > demo["report_mtime"]
  assert parse_markdown_table(demo["report"]) == parse_markdown_table(demo["first"][demo["first"].index("## Realism"):])
