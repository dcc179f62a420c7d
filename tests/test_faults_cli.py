"""Faults a user can cause, through the bin/ commands (issue #22): --help has no side effects, one job
per folder (workdir_lock), WOSAC's 32 rollouts and float coordinates, impossible training values, a
reader that goes away (`| head -1`), folders where files are expected. Each case checks the exit
code, one error line and no traceback on stderr, and that nothing already written was changed."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

import data_protos as dp
from decompgail_jax.data import tfrecord
from decompgail_jax.errors import UserError
from decompgail_jax.official import scenes as S
from decompgail_jax.submission import save_rollouts_npz
from decompgail_jax.train import workdir_lock

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "bin")
# One CPU device keeps each command's start-up short.
ENV = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
COMMANDS = sorted(n for n in os.listdir(BIN) if os.path.isfile(os.path.join(BIN, n))
                  and os.access(os.path.join(BIN, n), os.X_OK))
TOY = ["train.log_every=1", "train.eval_every=0", "train.checkpoint_every=1", "train.tensorboard=False",
       "train.async_checkpoint=False", "train.progress=False"]


def _run(cmd, *args, timeout=600, **kw):
  kw.setdefault("env", ENV)
  return subprocess.run([cmd, *map(str, args)], capture_output=True, text=True, timeout=timeout, **kw)


def _bin(name, *args, **kw):
  return _run(os.path.join(BIN, name), *args, **kw)


def _error_line(r, prog: str, rc: int = 2) -> str:
  """The one `prog: error:` line, last on stderr (log lines such as the device count may precede it)."""
  assert r.returncode == rc, r.stderr[-3000:]
  assert "Traceback" not in r.stderr, r.stderr[-3000:]
  errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
  assert len(errors) == 1 and errors[0].startswith(f"{prog}: error: "), r.stderr[-3000:]
  assert r.stderr.rstrip("\n").splitlines()[-1] == errors[0]
  return errors[0]


def _snapshot(root) -> dict:
  """Every file's bytes and every folder under `root` (symlinks not followed)."""
  out = {}
  for d, dirs, files in os.walk(root):
    rel = os.path.relpath(d, root)
    out[rel + "/"] = None
    for f in files:
      p = os.path.join(d, f)
      out[os.path.join(rel, f)] = os.readlink(p) if os.path.islink(p) else open(p, "rb").read()
  return out


# ---------------------------------------------------------------------------------------------
# 1. --help answers at once and does nothing else.

@pytest.fixture(scope="module")
def fake_root(tmp_path_factory):
  """A copy of bin/ beside the package (a link) and a stand-in .venv/bin/python that runs the real
  one but refuses pip: a command that ignored --help and set itself up would write here (or fail),
  never into the checkout or its environments."""
  base = tmp_path_factory.mktemp("help")
  root, home = base / "root", base / "home"
  (root / ".venv" / "bin").mkdir(parents=True)
  home.mkdir()
  for n in COMMANDS:
    (root / "bin" / n).parent.mkdir(exist_ok=True)
    (root / "bin" / n).write_bytes(open(os.path.join(BIN, n), "rb").read())
    os.chmod(root / "bin" / n, 0o755)
  for d in ("decompgail_jax", "benchmarks", "configs"):
    os.symlink(os.path.join(ROOT, d), root / d)
  py = root / ".venv" / "bin" / "python"
  py.write_text(f'#!/usr/bin/env bash\ncase " $* " in *" pip "*) echo "pip refused in the --help test" >&2; '
                f'exit 97 ;; esac\nexec "{sys.executable}" "$@"\n')
  os.chmod(py, 0o755)
  env = dict(ENV, HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"), PIP_NO_INDEX="1",
             PYTHON_WOSAC=str(base / "no-python3.11"))
  return root, home, env


def _flags(name: str):
  text = open(os.path.join(BIN, name)).read()
  wrapper = text.rstrip().endswith(f'/_py" {name} "$@"')  # argparse answers -h like --help there
  return ("--help",) if wrapper else ("--help", "-h")


@pytest.mark.parametrize("name", COMMANDS)
def test_help_prints_usage_and_does_nothing_else(fake_root, name):
  root, home, env = fake_root
  for flag in _flags(name):
    before = (_snapshot(root), _snapshot(home))
    r = _run(str(root / "bin" / name), flag, env=env, cwd=str(root), timeout=120)
    assert r.returncode == 0, f"{name} {flag}: rc {r.returncode}\n{r.stderr[-2000:]}"
    assert "usage:" in r.stdout.lower(), f"{name} {flag}: no usage text\n{r.stdout[-2000:]}"
    assert "Traceback" not in r.stderr and "error" not in r.stderr.lower(), r.stderr[-2000:]
    assert (_snapshot(root), _snapshot(home)) == before, f"{name} {flag} wrote files"


# ---------------------------------------------------------------------------------------------
# 2. One job per folder.

HOLD = ("import sys, time\nfrom decompgail_jax.train import workdir_lock\n"
        "with workdir_lock.locked(sys.argv[1]):\n  print('held', flush=True)\n  time.sleep(600)\n")


@contextlib.contextmanager
def _holder(path):
  """Another process holding `path`'s lock (killed with -9 at the end if still alive)."""
  p = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True, env=ENV)
  try:
    assert p.stdout.readline().strip() == "held"
    yield p
  finally:
    if p.poll() is None:
      p.kill()
    p.wait()
    p.stdout.close()


TRY = ("import sys\nfrom decompgail_jax.train import workdir_lock\ntry:\n  with workdir_lock.locked(sys.argv[1]):\n"
       "    print('free')\nexcept workdir_lock.WorkdirBusyError:\n  print('busy')\n")


def _free_elsewhere(path) -> bool:
  """Whether another process can take `path`'s lock now."""
  out = subprocess.run([sys.executable, "-c", TRY, str(path)], capture_output=True, text=True, env=ENV, timeout=300)
  assert out.stdout.strip() in ("free", "busy"), out.stderr[-2000:]
  return out.stdout.strip() == "free"


def _kill9(p) -> None:
  p.send_signal(signal.SIGKILL)
  p.wait()


def _busy(path, pid: int) -> str:
  return f"{path}: in use by pid {pid} on host {socket.gethostname()} (started "


def test_lock_is_per_folder_reentrant_and_taken_over_from_a_dead_holder(tmp_path):
  demo = tmp_path / "demo"
  with _holder(demo) as p:
    with pytest.raises(workdir_lock.WorkdirBusyError) as e:
      with workdir_lock.locked(str(demo)):
        pass
    assert _busy(demo, p.pid) in str(e.value) and str(e.value).endswith("wait for it or stop it")
    with workdir_lock.locked(str(demo / "bc")):  # another folder: no conflict
      pass
    _kill9(p)
  # The OS released the dead holder's lock: taken over, re-entrant, with runs/demo/bc inside it.
  with workdir_lock.locked(str(demo)):
    with workdir_lock.locked(str(demo)), workdir_lock.locked(str(demo / "bc")):
      assert workdir_lock.holder(str(demo)).startswith(f"pid {os.getpid()} on host ")
    assert _free_elsewhere(demo / "bc")  # released when the inner block ended
    assert not _free_elsewhere(demo)     # still held by the outer block
  assert _free_elsewhere(demo)


@pytest.fixture(scope="module")
def bc_first_run(tmp_path_factory):
  """A finished one-update toy BC run (in-process): its workdir and that run's metrics.jsonl."""
  import jax
  from decompgail_jax.configlib import load_config
  from decompgail_jax.train import bc, mesh as mesh_lib
  workdir = tmp_path_factory.mktemp("bc") / "run"
  cfg = load_config(os.path.join(ROOT, "configs", "bc_toy.py"), ["train.num_steps=1"] + TOY)
  bc.train_and_evaluate(cfg, str(workdir), mesh=mesh_lib.make_mesh(jax.devices()[:1]))
  return workdir, (workdir / "metrics.jsonl").read_bytes()


def test_second_train_bc_on_a_workdir_is_refused_then_takes_over(bc_first_run):
  workdir, first_log = bc_first_run
  args = ["--config", os.path.join(ROOT, "configs", "bc_toy.py"), "--workdir", workdir, "--allow-config-change",
          "train.num_steps=2", *TOY]  # one update more than the first run's: a changed setting, allowed
  with _holder(workdir) as p:
    before = _snapshot(workdir)
    line = _error_line(_bin("train_bc", *args), "train_bc")
    assert _busy(workdir, p.pid) in line and line.endswith("wait for it or stop it")
    assert _snapshot(workdir) == before  # not a byte changed, the lock's record included
    _kill9(p)
  r = _bin("train_bc", *args)  # the dead holder's lock is taken over; the run resumes at update 1
  assert r.returncode == 0, r.stderr[-3000:]
  log = (workdir / "metrics.jsonl").read_bytes()
  assert log.startswith(first_log) and len(log) > len(first_log)
  assert [json.loads(x)["step"] for x in log.splitlines()][-1] == 2


def test_resume_with_another_learning_rate_is_refused(bc_first_run):
  workdir, _ = bc_first_run
  before = _snapshot(workdir)
  r = _bin("train_bc", "--config", os.path.join(ROOT, "configs", "bc_toy.py"), "--workdir", workdir,
           "train.learning_rate=0.01", "train.num_steps=5", *TOY)
  line = _error_line(r, "train_bc")
  assert line.startswith(f"train_bc: error: {workdir}: the checkpoint was trained with other settings (")
  assert "train.learning_rate: 0.0005 -> 0.01" in line and line.endswith("or --allow-config-change to continue anyway")
  after = _snapshot(workdir)
  assert after.pop("./.lock") != before.pop("./.lock")  # the refused run held the lock (its record is new)
  assert after == before


def _preprocess_args(tmp_path):
  (tmp_path / "in").mkdir(exist_ok=True)
  tfrecord.write_tfrecord(tmp_path / "in" / "a.tfrecord", [dp.make_scenario("x"), dp.make_scenario("y")])
  return ["--input", tmp_path / "in", "--output", tmp_path / "cache", "--workers", 1, "--quiet"]


def test_second_preprocess_on_an_output_folder_is_refused(tmp_path, capsys):
  from decompgail_jax.cli import preprocess as cli
  args = _preprocess_args(tmp_path)
  assert cli.main([str(a) for a in args]) == 0
  out = tmp_path / "cache"
  with _holder(out) as p:
    before = _snapshot(out)
    line = _error_line(_bin("preprocess", *args), "preprocess")
    assert _busy(out, p.pid) in line
    assert _snapshot(out) == before
    _kill9(p)
  manifest = (out / "manifest.json").read_text()
  assert cli.main([str(a) for a in args]) == 0  # taken over: every shard reused
  assert json.loads((out / "manifest.json").read_text())["scenario_ids"] == json.loads(manifest)["scenario_ids"]


def test_second_demo_and_train_gail_on_a_workdir_are_refused(tmp_path):
  work = tmp_path / "demo"
  work.mkdir()
  (work / "report.md").write_text("the first demo's report\n")
  with _holder(work) as p:
    before = _snapshot(work)
    # bin/_py demo: bin/demo would run bin/setup first (not this test's business).
    r = _bin("_py", "demo", "--config", "configs/demo.py:smoke", f"workdir={work}", f"data_root={tmp_path / 'syn'}",
             f"cache_root={tmp_path / 'cache'}", cwd=ROOT)
    assert _busy(work, p.pid) in _error_line(r, "demo")
    assert _snapshot(work) == before
    assert not (tmp_path / "syn").exists() and not (tmp_path / "cache").exists()  # refused before any work
    r = _bin("train_gail", "--config", f"configs/decompgail.py:{tmp_path / 'cache'},tiny", "--init", tmp_path / "bc",
             "--workdir", work, "gail.progress=False", cwd=ROOT)
    assert _busy(work, p.pid) in _error_line(r, "train_gail")
    assert _snapshot(work) == before


# ---------------------------------------------------------------------------------------------
# 3. bin/evaluate: 32 rollouts unless told otherwise, R in the JSON; float coordinates only.

@pytest.fixture(scope="module")
def scen(tmp_path_factory):
  d = tmp_path_factory.mktemp("eval")
  protos = [S.make_scenario(f"syn-{i}", seed=i, origin=(1000.0 * i, 0.0)) for i in range(2)]
  path = d / "s.tfrecord"
  tfrecord.write_tfrecord(path, [p.SerializeToString() for p in protos])
  scs = S.parse_all(protos)
  files = {}
  for name, R in (("r32", 32), ("r4", 4)):
    files[name] = d / f"{name}.npz"
    save_rollouts_npz(str(files[name]), S.log_replay(scs, R))
  ints = {k: (v.astype(np.int64) if k in ("x", "y") else v) for k, v in S.log_replay(scs, 32).items()}
  files["int"] = d / "int.npz"
  np.savez(files["int"], **ints)  # save_rollouts_npz would take it too: it checks shapes only
  return d, path, files


def test_evaluate_wants_32_rollouts_and_float_coordinates(scen, tmp_path):
  _, path, files = scen
  out = tmp_path / "out.json"
  out.write_text("an earlier evaluation\n")
  line = _error_line(_bin("evaluate", "--scenarios", path, "--rollouts", files["r4"], "--json", out), "evaluate")
  assert f"{files['r4']}: 4 rollouts per scenario, WOSAC scores exactly 32" in line and "--allow-rollouts 4" in line
  line = _error_line(_bin("evaluate", "--scenarios", path, "--rollouts", files["int"], "--json", out), "evaluate")
  assert f"{files['int']}: field x has dtype int64, want floating-point" in line
  assert out.read_text() == "an earlier evaluation\n"


def test_export_submission_refuses_integer_coordinates(scen, tmp_path):
  _, path, files = scen
  out = tmp_path / "sub.tar.gz"
  line = _error_line(_bin("export_submission", "--rollouts", files["int"], "--scenarios", path, "--output", out,
                          "--num-params", "100", "--no-progress"), "export_submission")
  assert f"{files['int']}: field x has dtype int64" in line
  assert not out.exists()


def test_evaluate_records_the_rollout_count(scen, tmp_path, monkeypatch, capsys):
  """--allow-rollouts R accepts R != 32 and the JSON says R (the metrics themselves: test_metrics_scene)."""
  from decompgail_jax.cli import evaluate as cli
  from decompgail_jax.metrics import evaluate as ev
  _, path, files = scen
  seen = []

  def fake(scenes, matched, config, scenario_ids, batch_size, progress, timings):
    seen.append(sorted({int(m.x.shape[0]) for m in matched}))
    timings["compile_s"] = 0.0
    return {"scenarios": {}, "aggregate": {"metametric": 0.5, "min_average_displacement_error": 1.0}, "buckets": {}}

  monkeypatch.setattr(ev, "evaluate_rollouts", fake)
  for name, extra, R in (("r4", ["--allow-rollouts", "4"], 4), ("r32", [], 32)):
    out = tmp_path / f"{name}.json"
    assert cli.main(["--scenarios", str(path), "--rollouts", str(files[name]), "--json", str(out), *extra]) == 0
    assert json.loads(out.read_text())["num_rollouts"] == R and seen[-1] == [R]
  with pytest.raises(UserError, match="4 rollouts per scenario.*--allow-rollouts says 8"):
    cli.main(["--scenarios", str(path), "--rollouts", str(files["r4"]), "--json", str(tmp_path / "x.json"),
              "--allow-rollouts", "8"])


# ---------------------------------------------------------------------------------------------
# 4. Impossible training values: one config error naming the field, before any work.

def test_train_bc_negative_num_steps_is_a_config_error(tmp_path):
  r = _bin("train_bc", "--config", os.path.join(ROOT, "configs", "bc_toy.py"), "--workdir", tmp_path / "w",
           "train.num_steps=-3")
  assert _error_line(r, "train_bc") == "train_bc: error: config: train.num_steps=-3: must be >= 1"
  assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("override, field", [
    ("global_batch=0", "train.global_batch=0"), ("log_every=0", "train.log_every=0"),
    ("checkpoint_every=-1", "train.checkpoint_every=-1"), ("keep=0", "train.keep=0"),
    ("learning_rate=0.0", "train.learning_rate=0.0"), ("learning_rate=-0.001", "train.learning_rate=-0.001"),
    ("grad_accum_steps=0", "train.grad_accum_steps=0"), ("eval_every=-2", "train.eval_every=-2")])
def test_train_bc_impossible_values(tmp_path, override, field):
  from decompgail_jax.configlib import load_config
  from decompgail_jax.train import bc
  cfg = load_config(os.path.join(ROOT, "configs", "bc_toy.py"), [f"train.{override}"])
  with pytest.raises(UserError, match=f"^config: {field}: must be"):
    bc.train_and_evaluate(cfg, str(tmp_path / "w"))
  assert not (tmp_path / "w").exists()


def test_train_gail_zero_iterations_is_a_config_error(tmp_path):
  r = _bin("train_gail", "--config", f"configs/decompgail.py:{tmp_path / 'cache'},tiny", "--init", tmp_path / "bc",
           "--workdir", tmp_path / "w", "gail.num_iterations=0", cwd=ROOT)
  assert _error_line(r, "train_gail") == "train_gail: error: config: gail.num_iterations=0: must be >= 1"
  assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("override, field", [
    ("gail.global_batch=-8", "gail.global_batch=-8"), ("gail.log_every=0", "gail.log_every=0"),
    ("gail.checkpoint_every=0", "gail.checkpoint_every=0"), ("gail.keep=0", "gail.keep=0"),
    ("gail.policy_optim.learning_rate=0.0", "gail.policy_optim.learning_rate=0.0"),
    ("gail.disc_optim.learning_rate=-1.0", "gail.disc_optim.learning_rate=-1.0")])
def test_train_gail_impossible_values(tmp_path, override, field):
  from decompgail_jax.configlib import load_config
  from decompgail_jax.train import gail
  cfg = load_config(os.path.join(ROOT, f"configs/decompgail.py:{tmp_path / 'cache'},tiny"), [override])
  with pytest.raises(UserError, match=f"^config: {field}: must be"):
    gail.train_and_evaluate(cfg, str(tmp_path / "w"), init=str(tmp_path / "bc"))
  assert not (tmp_path / "w").exists()


# ---------------------------------------------------------------------------------------------
# 5. A reader that goes away (`bin/inspect_scenario FILE | head -1`) is a quiet exit.

def test_closed_stdout_is_a_quiet_exit(tmp_path):
  path = tmp_path / "s.tfrecord"
  tfrecord.write_tfrecord(path, [dp.make_scenario("first")])
  p = subprocess.Popen([os.path.join(BIN, "inspect_scenario"), str(path)], stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, env=ENV)
  p.stdout.close()  # gone before the command writes, as `head -1` after its line
  err = p.stderr.read().decode()
  p.stderr.close()
  assert p.wait(timeout=600) == 128 + signal.SIGPIPE
  assert err == "", err[-2000:]


# ---------------------------------------------------------------------------------------------
# 6. A folder where files are expected: the hint to give 'DIR/*'.

def test_folder_instead_of_files_gets_a_hint(scen, tmp_path):
  d, path, files = scen
  line = _error_line(_bin("evaluate", "--scenarios", d, "--rollouts", files["r32"], "--json", tmp_path / "o.json"),
                     "evaluate")
  assert f"{d}: is a folder, not a scenario file; give its files, e.g. '{d}/*' (quoted)" in line
  nested = tmp_path / "womd"
  (nested / "training").mkdir(parents=True)
  tfrecord.write_tfrecord(nested / "training" / "a.tfrecord", [dp.make_scenario("x")])
  line = _error_line(_bin("preprocess", "--input", nested, "--output", tmp_path / "cache"), "preprocess")
  assert f"'{nested}/*/*.tfrecord*' (quoted)" in line
  assert not (tmp_path / "cache").exists()
  line = _error_line(_bin("inspect_scenario", d), "inspect_scenario")
  assert f"{d}: is a folder, not a scenario file" in line


def test_folder_hints_in_process(scen, tmp_path):
  from decompgail_jax.cli import evaluate, export_submission, preprocess
  d, path, files = scen
  (tmp_path / "a").mkdir()
  (tmp_path / "b").mkdir()
  with pytest.raises(UserError, match=r"matches only folders.*give their files"):
    preprocess.main(["--input", str(tmp_path / "*"), "--output", str(tmp_path / "c")])  # fixture folders only
  with pytest.raises(UserError, match=f"{d}: is a folder, not a scenario file; give its files"):
    export_submission.main(["--rollouts", str(files["r32"]), "--scenarios", str(d), "--output",
                            str(tmp_path / "s.tar.gz"), "--num-params", "1", "--no-progress", "--set", "account_name=x@y.z",
                            "--set", "affiliation=N"])
  with pytest.raises(UserError, match="--json .*: is a folder; give a file path"):
    evaluate.main(["--scenarios", str(path), "--rollouts", str(files["r32"]), "--json", str(tmp_path)])
  (tmp_path / "afile").write_text("x")
  with pytest.raises(UserError, match="is a file, not a cache folder"):
    preprocess.main(["--input", str(path), "--output", str(tmp_path / "afile")])
