"""WOSAC submission export: validation, parameter-count strings, shards, tarball and round trips."""
import os
import re
import tarfile

import numpy as np
import pytest

from decompgail_jax import submission as sub
from decompgail_jax.cli import export_submission
from decompgail_jax.data.tfrecord import write_tfrecord
from decompgail_jax.errors import UserError
from decompgail_jax.official import scenes

META = dict(account_name="me@example.com", unique_method_name="test-method", authors=["A. Author", "B. Author"],
            affiliation="Nowhere", description="a test", method_link="https://example.com", uses_lidar_data=False,
            uses_camera_data=False, uses_public_model_pretraining=False, public_model_names=[],
            num_model_parameters="7M", acknowledge_complies_with_closed_loop_requirement=True)


def _rollouts(num_scenarios=3, seed=0, pad=1):
  """Random finite rollouts for scenarios with 2..4 agents, padded to A = 4 + pad agents with -1 ids."""
  rng = np.random.default_rng(seed)
  S, R, A, T = num_scenarios, 32, 4 + pad, 80
  d = {k: rng.normal(size=(S, R, A, T)).astype(np.float32) * 100 for k in sub.ROLLOUT_KEYS}
  oid = np.full((S, A), -1, np.int64)
  ids = {}
  for s in range(S):
    n = 2 + s % 3
    oid[s, :n] = 1000 * (s + 1) + np.arange(n)
    ids[f"sc-{s}"] = oid[s, :n].copy()
    for k in sub.ROLLOUT_KEYS:
      d[k][s, :, n:] = 0.0  # padding rows hold zeros (what read_submission gives back)
  d["object_id"] = oid
  d["scenario_id"] = np.asarray([f"sc-{s}" for s in range(S)])
  return d, ids


def _tight(d):
  """Drops trailing all-padding agent columns (read_submission pads to the largest real count)."""
  A = int((d["object_id"] >= 0).sum(1).max())
  return {k: (v[:, :, :A] if v.ndim == 4 else v[:, :A] if k == "object_id" else v) for k, v in d.items()}


def _assert_same(a, b):
  assert set(a) == set(b)
  for k in a:
    np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_validate_accepts_good_rollouts():
  d, ids = _rollouts()
  sub.validate_rollouts(d, ids)


@pytest.mark.parametrize("break_it, message", [
    (lambda d, ids: d["object_id"].__setitem__((1, 0), -1), "scenario sc-1: sim agent 2000 is missing"),
    (lambda d, ids: d["object_id"].__setitem__((1, 3), 777), "scenario sc-1: agent 777 is not a sim agent"),
    (lambda d, ids: d["object_id"].__setitem__((2, 1), 3000), "scenario sc-2: agent 3000 appears more than once"),
    (lambda d, ids: d["x"].__setitem__((2, 5, 3, 17), np.nan), "scenario sc-2: agent 3003: non-finite x at rollout 5 step 17"),
    (lambda d, ids: d["heading"].__setitem__((0, 31, 1, 79), np.inf), "scenario sc-0: agent 1001: non-finite heading"),
    (lambda d, ids: ids.__setitem__("sc-9", np.array([5])), "scenario sc-9 has no rollouts"),
    (lambda d, ids: ids.pop("sc-0"), "scenario sc-0 is not among the scenarios"),
    (lambda d, ids: d["scenario_id"].__setitem__(2, "sc-0"), "scenario sc-0 appears more than once"),
])
def test_validation_errors_name_scenario_and_agent(break_it, message):
  d, ids = _rollouts()
  d["scenario_id"] = d["scenario_id"].astype("<U8")
  break_it(d, ids)
  with pytest.raises(UserError) as e:
    sub.validate_rollouts(d, ids)
  assert message in str(e.value)
  assert "\n" not in str(e.value)


def test_validation_of_counts():
  d, ids = _rollouts()
  short = {k: (v[:, :31] if v.ndim == 4 else v) for k, v in d.items()}
  with pytest.raises(UserError, match="31 rollouts per scenario, WOSAC wants exactly 32"):
    sub.validate_rollouts(short, ids)
  steps = {k: (v[..., :79] if v.ndim == 4 else v) for k, v in d.items()}
  with pytest.raises(UserError, match="79 steps per rollout, WOSAC wants exactly 80"):
    sub.validate_rollouts(steps, ids)
  sub.validate_rollouts(short, ids, n_rollouts=None)  # any R when asked


@pytest.mark.parametrize("n, want", [
    (0, "0"), (24, "24"), (999, "999"), (1000, "1K"), (1499, "1K"), (1500, "2K"), (200_000, "200K"),
    (999_499, "999K"), (999_500, "1M"),  # 999.5K rounds half up to 1000K = 1M
    (1_161_344, "1M"), (7_001_024, "7M"), (63_500_000, "64M"), (12_345_678_901, "12B")])
def test_format_num_params(n, want):
  assert sub.format_num_params(n) == want
  assert re.fullmatch(r"\d+[KMB]?", want)


def test_metadata_checks():
  with pytest.raises(UserError, match="field account_name is empty"):
    sub.check_metadata({**META, "account_name": ""})
  with pytest.raises(UserError, match="field num_model_parameters must be an integer"):
    sub.check_metadata({**META, "num_model_parameters": "1.2M"})
  with pytest.raises(UserError, match="public_model_names is empty"):
    sub.check_metadata({**META, "uses_public_model_pretraining": True})
  with pytest.raises(UserError, match="unknown field colour"):
    sub.check_metadata({**META, "colour": "red"})
  with pytest.raises(UserError, match="uses_lidar_data must be true or false"):
    sub.check_metadata({**META, "uses_lidar_data": "no"})
  assert sub.check_metadata({**META, "num_model_parameters": 1_161_344})["num_model_parameters"] == "1M"


def test_tarball_round_trip_bare_names_and_shard_names(tmp_path):
  d, ids = _rollouts(num_scenarios=5)
  out = str(tmp_path / "sub.tar.gz")
  assert sub.write_submission(d, META, out, scenarios_per_shard=2, progress=False) == [out]
  with tarfile.open(out) as tar:
    names = tar.getnames()
  # 5 scenarios at 2 per shard = 3 shards, at the archive root.
  assert names == ["submission.binproto-00000-of-00003", "submission.binproto-00001-of-00003",
                   "submission.binproto-00002-of-00003"]
  assert all("/" not in n and sub.SHARD_RE.fullmatch(n) for n in names)
  assert all(re.fullmatch(r".*\.binproto(-\d{5}-of-\d{5})?", n) for n in names)
  back = sub.read_submission(out)
  _assert_same(back, _tight(d))
  meta = sub.read_submission_metadata(out)
  assert meta == {**META, "authors": META["authors"], "public_model_names": []}
  assert not [f for f in os.listdir(tmp_path) if ".tmp-" in f]  # atomic: no temporary left behind


def test_shard_directory_and_single_binproto(tmp_path):
  d, _ = _rollouts(num_scenarios=3)
  shards = sub.write_submission(d, META, str(tmp_path / "shards"), scenarios_per_shard=1, progress=False)
  assert [os.path.basename(p) for p in shards] == [f"submission.binproto-{k:05d}-of-00003" for k in range(3)]
  _assert_same(sub.read_submission(str(tmp_path / "shards")), _tight(d))
  _assert_same(sub.read_submission(str(tmp_path / "shards" / "submission.binproto-*")), _tight(d))
  _assert_same(sub.read_submission(shards[1:2]), _tight({k: v[1:2] for k, v in d.items()}))
  one = sub.write_submission(d, META, str(tmp_path / "all.binproto"), progress=False)
  assert one == [str(tmp_path / "all.binproto")]
  _assert_same(sub.read_submission(one[0]), _tight(d))
  # The serialized proto is what the official spec reads: 32 joint scenes of 80-step trajectories.
  from waymo_open_dataset.protos import sim_agents_submission_pb2
  msg = sim_agents_submission_pb2.SimAgentsChallengeSubmission.FromString(open(one[0], "rb").read())
  assert msg.submission_type == msg.SIM_AGENTS_SUBMISSION
  sr = msg.scenario_rollouts[2]
  assert sr.scenario_id == "sc-2" and len(sr.joint_scenes) == 32
  assert [t.object_id for t in sr.joint_scenes[0].simulated_trajectories] == [3000, 3001, 3002, 3003]
  assert len(sr.joint_scenes[7].simulated_trajectories[1].heading) == 80
  assert sr.joint_scenes[7].simulated_trajectories[1].heading[9] == d["heading"][2, 7, 1, 9]


def test_read_submission_errors(tmp_path):
  p = tmp_path / "junk.binproto"
  p.write_bytes(b"\xff\xff\xff garbage")
  with pytest.raises(UserError, match="junk.binproto: not a SimAgentsChallengeSubmission"):
    sub.read_submission(str(p))
  with pytest.raises(FileNotFoundError):
    sub.read_submission(str(tmp_path / "missing.tar.gz"))
  d, _ = _rollouts(num_scenarios=2)
  first = {k: v[:1] for k, v in d.items()}
  (tmp_path / "s1").mkdir()
  sub.write_submission(first, META, str(tmp_path / "s1" / "a.binproto"), progress=False)
  sub.write_submission(first, META, str(tmp_path / "s1" / "b.binproto"), progress=False)
  with pytest.raises(UserError, match="scenario sc-0 also appears in"):
    sub.read_submission(str(tmp_path / "s1"))


def _scenario_files(tmp_path):
  protos = [scenes.make_scenario("exp-a", seed=0), scenes.make_scenario("exp-b", seed=1, origin=(500.0, 20.0))]
  path = str(tmp_path / "scenarios.tfrecord")
  write_tfrecord(path, [p.SerializeToString() for p in protos])
  return path, scenes.log_replay(scenes.parse_all(protos))


def test_cli_export_round_trip(tmp_path, capsys):
  tfr, ro = _scenario_files(tmp_path)
  npz = str(tmp_path / "ro.npz")
  sub.save_rollouts_npz(npz, ro)
  out = str(tmp_path / "out.tar.gz")
  rc = export_submission.main(["--rollouts", npz, "--scenarios", str(tmp_path / "scen*.tfrecord"), "--output", out,
                               "--num-params", "1161344", "--set", "account_name=me@example.com",
                               "--set", "affiliation=Nowhere", "--no-progress"])
  assert rc == 0
  assert "wrote 2 scenarios in 1 shard(s)" in capsys.readouterr().out
  with tarfile.open(out) as tar:
    assert tar.getnames() == ["submission.binproto-00000-of-00001"]
  back = sub.read_submission(out)
  # Sim agents: 5 of the 6 tracks (id 1005 appears only at step 20); log replay round-trips exactly.
  assert back["object_id"].tolist() == [[1001, 1002, 1003, 1004, 1006]] * 2
  _assert_same(back, ro)
  meta = sub.read_submission_metadata(out)
  assert meta["num_model_parameters"] == "1M" and meta["account_name"] == "me@example.com"
  assert meta["unique_method_name"] == "DecompGAIL-JAX" and meta["acknowledge_complies_with_closed_loop_requirement"]


def test_cli_export_refuses_before_writing(tmp_path):
  tfr, ro = _scenario_files(tmp_path)
  ro = {k: (np.pad(v, [(0, 0), (0, 0), (0, 1), (0, 0)] if v.ndim == 4 else [(0, 0), (0, 1)],
                    constant_values=-1 if k == "object_id" else 0) if k != "scenario_id" else v) for k, v in ro.items()}
  ro["object_id"][1, 5] = 1005  # an extra agent that is not valid at the current step
  npz = str(tmp_path / "ro.npz")
  sub.save_rollouts_npz(npz, ro)
  out = str(tmp_path / "out.tar.gz")
  base = ["--rollouts", npz, "--scenarios", tfr, "--output", out, "--set", "account_name=x@y.z",
          "--set", "affiliation=N", "--no-progress"]
  with pytest.raises(UserError, match="scenario exp-b: agent 1005 is not a sim agent"):
    export_submission.main(base + ["--num-params", "100"])
  with pytest.raises(UserError, match="exactly one of --checkpoint DIR or --num-params N"):
    export_submission.main(base)
  with pytest.raises(UserError, match="--num-params: '1.2M' is not an integer"):
    export_submission.main(base + ["--num-params", "1.2M"])
  assert not os.path.exists(out)
  sub.save_rollouts_npz(npz, {k: v[:1] for k, v in _scenario_files(tmp_path)[1].items()})
  with pytest.raises(UserError, match="scenario exp-b has no rollouts"):
    export_submission.main(base + ["--num-params", "100"])
  assert not os.path.exists(out)
  assert export_submission.main(base + ["--num-params", "100", "--partial"]) == 0  # local subsets on request


def test_cli_counts_params_from_a_checkpoint(tmp_path, capsys):
  jnp = pytest.importorskip("jax.numpy")
  from decompgail_jax.train import checkpointing
  # 1024 x 1134 kernel + 128 bias = 1161216 + 128 = 1161344 parameters -> "1M".
  state = {"params": {"dense": {"kernel": jnp.zeros((1024, 1134), jnp.float32), "bias": jnp.zeros(128)}},
           "step": jnp.asarray(3)}
  ckpt = checkpointing.Checkpointer(str(tmp_path / "run"), keep_best=0, async_save=False)
  ckpt.save(3, state)
  ckpt.close()
  tfr, ro = _scenario_files(tmp_path)
  npz = str(tmp_path / "ro.npz")
  sub.save_rollouts_npz(npz, ro)
  out = str(tmp_path / "out.binproto")
  assert export_submission.main(["--rollouts", npz, "--scenarios", tfr, "--output", out, "--checkpoint",
                                 str(tmp_path / "run"), "--set", "account_name=x@y.z", "--set", "affiliation=N",
                                 "--no-progress"]) == 0
  assert sub.read_submission_metadata(out)["num_model_parameters"] == "1M"
