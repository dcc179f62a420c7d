"""Faults a user can cause or meet (#22): damaged checkpoints, non-finite scenes, truncated TFRecords, bad
rollout files, corrupt caches, an --output that is a file, a full disk. Each gives one line naming the
file (and record / field / leaf), and nothing already written is lost or changed."""
import errno
import glob
import json
import os
import subprocess
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest

import data_protos as dp
from decompgail_jax.data import cache, preprocess as pp, scenario as scn, tfrecord
from decompgail_jax.data.config import default_data_config
from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing as ck, mesh as mesh_lib, state as state_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bin(name, *args):
  return subprocess.run([os.path.join(ROOT, "bin", name), *map(str, args)], capture_output=True, text=True, timeout=300)


def _one_line(r, *needles):
  """A bin/ command's user error: exit 2, one error line on stderr (the last; progress bars and log lines
  may come before it) naming `needles`, no traceback."""
  assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
  lines = [line for line in r.stderr.splitlines() if line.strip()]
  assert "Traceback" not in r.stderr and sum(": error: " in line for line in lines) == 1, r.stderr[-2000:]
  assert ": error: " in lines[-1], r.stderr[-2000:]
  for n in needles:
    assert str(n) in lines[-1], (n, r.stderr)


def _snapshot(root) -> dict:
  """{relative path: bytes} of every file under `root` (to check nothing was changed or lost)."""
  out = {}
  for p in sorted(glob.glob(os.path.join(root, "**"), recursive=True)):
    if os.path.isfile(p):
      with open(p, "rb") as f:
        out[os.path.relpath(p, root)] = f.read()
  return out


# ----------------------------------------------------------------------------------------------
# 1. Checkpoints: integrity digest, non-finite leaves, truncated files, another model's tree.

# Random bits with bit 30 clear (finite floats): incompressible, so zstd stores them verbatim and the test
# can find and damage them on disk.
KERNEL = (np.random.default_rng(0).integers(0, 2**32, (30, 40), dtype=np.uint32) & 0xBFFFFFFF).view(np.float32)


def _init(key, width=40):
  del key
  return {"dense": {"kernel": jnp.asarray(KERNEL[:, :width]), "bias": jnp.zeros(width)}}


@pytest.fixture(scope="module")
def tiny():
  mesh = mesh_lib.make_mesh(jax.devices()[:1])
  tx = optax.adamw(1e-3)
  key = jax.random.key(7)
  state = state_lib.create_train_state(_init, tx, key, mesh)
  abstract = state_lib.abstract_train_state(_init, tx, key, mesh)
  other = state_lib.abstract_train_state(lambda k: _init(k, width=39), tx, key, mesh)  # "another preset"
  return state, abstract, other


def _saved(tmp_path, state, step=1):
  c = ck.Checkpointer(tmp_path, vocab_hash="v1")
  c.save(step, state)
  c.close()
  return os.path.join(tmp_path, "checkpoints", str(step))


def _file_holding(step_dir, data: bytes) -> tuple[str, int]:
  """(file, offset) of the array file that stores `data` (OCDBT keeps the zarr chunks uncompressed here)."""
  for p in glob.glob(os.path.join(step_dir, "state", "**"), recursive=True):
    if os.path.isfile(p):
      with open(p, "rb") as f:
        i = f.read().find(data)
      if i >= 0:
        return p, i
  raise AssertionError("kernel bytes not found in the checkpoint files")


def _patch(path, offset, data: bytes):
  with open(path, "r+b") as f:
    f.seek(offset)
    f.write(data)


def _drop_digest(step_dir):
  """Rewrites the step's meta as older versions wrote it (no digest)."""
  meta_path = os.path.join(step_dir, "meta", "metadata")
  with open(meta_path) as f:
    meta = json.load(f)
  meta.pop(ck.DIGEST_KEY, None)
  with open(meta_path, "w") as f:
    json.dump(meta, f)


def test_flipped_bytes_are_refused_by_both_restores(tmp_path, tiny):
  state, abstract, _ = tiny
  step_dir = _saved(tmp_path, state)
  path, off = _file_holding(step_dir, KERNEL.tobytes()[400:432])
  with open(path, "rb") as f:
    f.seek(off + 8)
    low = f.read(2)
  _patch(path, off + 8, bytes(b ^ 0xFF for b in low))  # two flipped mantissa bytes: finite, wrong values
  before = _snapshot(tmp_path)
  with open(os.path.join(step_dir, "meta", "metadata")) as f:
    assert "params/dense/kernel" in json.load(f)[ck.DIGEST_KEY]["leaves"]
  with pytest.raises(ck.CorruptCheckpointError) as e:
    ck.restore_latest(tmp_path, abstract, vocab_hash="v1")
  msg = str(e.value)
  assert "\n" not in msg and "checkpoints/1" in msg and "params/dense/kernel" in msg and "digest" in msg
  with pytest.raises(ck.CorruptCheckpointError, match="params/dense/kernel"):
    ck.restore_params(tmp_path)
  assert _snapshot(tmp_path) == before  # refusing touches nothing


def test_nan_leaf_is_refused_with_or_without_a_digest(tmp_path, tiny):
  state, abstract, _ = tiny
  step_dir = _saved(tmp_path, state)
  path, off = _file_holding(step_dir, KERNEL.tobytes()[400:432])
  _patch(path, off, np.full(2, np.nan, np.float32).tobytes())
  _drop_digest(step_dir)  # an older checkpoint: only the finite check can catch it
  for restore in (lambda: ck.restore_latest(tmp_path, abstract), lambda: ck.restore_params(tmp_path)):
    with pytest.raises(ck.CorruptCheckpointError) as e:
      restore()
    assert "\n" not in str(e.value) and "checkpoints/1" in str(e.value)
    assert "params/dense/kernel has non-finite values" in str(e.value)


def test_bin_rollout_refuses_a_policy_with_a_nan(tmp_path):
  """The reported symptom: an older (digest-less) policy with a NaN leaf rolled out with every agent
  standing still, exit 0. Now: exit 2, one line naming the checkpoint and the leaf."""
  params = ck.restore_params("bc_nano_synthetic")
  workdir, step = ck.resolve_step("bc_nano_synthetic", "latest")
  shipped = ck.Checkpointer(workdir, keep_best=0, read_only=True)
  vocab_hash = shipped.read_meta(step)["vocab_hash"]
  shipped.close()
  flat, treedef = jax.tree_util.tree_flatten_with_path(params)
  name = "/".join(str(k.key) for k in flat[0][0])  # params are nested dicts
  leaves = [np.array(v) for _, v in flat]
  leaves[0].reshape(-1)[3] = np.nan
  policy = tmp_path / "policy"
  c = ck.Checkpointer(policy, config=ck.read_checkpoint_config("bc_nano_synthetic"), vocab_hash=vocab_hash, keep=1,
                      keep_best=0, async_save=False)
  c.save(step, {"params": jax.tree_util.tree_unflatten(treedef, leaves)})
  c.close()
  _drop_digest(policy / "checkpoints" / str(step))
  scen = tmp_path / "s.tfrecord"
  tfrecord.write_tfrecord(scen, [dp.make_scenario("s0")])
  r = _bin("rollout", "--checkpoint", policy, "--scenarios", scen, "--num-rollouts", 2, "--output", tmp_path / "r.npz")
  _one_line(r, f"{policy}/checkpoints/{step}: checkpoint leaf params/{name} has non-finite values")
  assert not os.path.exists(tmp_path / "r.npz")


def test_checkpoint_without_digest_still_restores(tmp_path, tiny):
  state, abstract, _ = tiny
  _drop_digest(_saved(tmp_path, state))
  r = ck.restore_latest(tmp_path, abstract, vocab_hash="v1")
  np.testing.assert_array_equal(np.asarray(r.params["dense"]["kernel"]), KERNEL)
  np.testing.assert_array_equal(np.asarray(ck.restore_params(tmp_path)["dense"]["kernel"]), KERNEL)


def test_truncated_array_file_is_one_line(tmp_path, tiny):
  state, abstract, _ = tiny
  step_dir = _saved(tmp_path, state)
  path, _ = _file_holding(step_dir, KERNEL.tobytes()[400:432])
  os.truncate(path, os.path.getsize(path) // 2)
  for restore in (lambda: ck.restore_latest(tmp_path, abstract), lambda: ck.restore_params(tmp_path)):
    with pytest.raises(ck.CorruptCheckpointError) as e:
      restore()
    assert "\n" not in str(e.value) and "checkpoints/1: checkpoint cannot be read" in str(e.value)


def test_truncated_metadata_is_one_line(tmp_path, tiny):
  state, abstract, _ = tiny
  step_dir = _saved(tmp_path, state)
  meta = os.path.join(step_dir, "state", "_METADATA")
  os.truncate(meta, os.path.getsize(meta) // 2)
  with pytest.raises(ck.CorruptCheckpointError, match=r"checkpoints/1: checkpoint metadata cannot be read") as e:
    ck.restore_latest(tmp_path, abstract)
  assert "\n" not in str(e.value)


def test_resuming_with_another_model_names_workdir_and_leaf(tmp_path, tiny):
  state, _, other = tiny
  _saved(tmp_path, state)
  before = _snapshot(tmp_path)
  with pytest.raises(UserError) as e:
    ck.restore_latest(tmp_path, other, vocab_hash="v1")
  msg = str(e.value)
  assert "\n" not in msg and msg.startswith(f"{tmp_path}: checkpoint step 1 leaf params/dense/bias has shape (40,)")
  assert "(39,)" in msg and "another model preset" in msg
  _, abstract, _ = tiny
  with pytest.raises(UserError, match=r"no leaf params/extra"):
    ck.restore_latest(tmp_path, abstract.replace(params={**abstract.params, "extra": abstract.params["dense"]["bias"]}))
  assert _snapshot(tmp_path) == before


def test_full_disk_during_a_checkpoint_write(tmp_path, tiny, monkeypatch):
  state, abstract, _ = tiny
  c = ck.Checkpointer(tmp_path, vocab_hash="v1")
  c.save(1, state)
  c.wait()
  before = _snapshot(tmp_path / "checkpoints" / "1")

  async def disk_full(self, x, directory):  # the background commit of the JSON items fails
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory / self._filename))
  monkeypatch.setattr(ocp.JsonCheckpointHandler, "_save_fn", disk_full)
  c.save(2, state.replace(step=jnp.int32(2)))
  with pytest.raises(UserError) as e:
    c.close()
  msg = str(e.value)
  assert "\n" not in msg and "no space left on device" in msg and "last complete checkpoint is step 1" in msg
  monkeypatch.undo()
  assert not os.path.exists(tmp_path / "checkpoints" / "2")  # never renamed into place
  assert _snapshot(tmp_path / "checkpoints" / "1") == before
  r = ck.restore_latest(tmp_path, abstract, vocab_hash="v1")  # resumes from the last complete step
  assert int(r.step) == 0
  np.testing.assert_array_equal(np.asarray(r.params["dense"]["kernel"]), KERNEL)


# ----------------------------------------------------------------------------------------------
# 2. Non-finite scenes: skipped and named by preprocessing, refused by the metrics.

def _proto(sid, **kw):
  from waymo_open_dataset.protos import scenario_pb2
  sc = scenario_pb2.Scenario()
  sc.ParseFromString(dp.make_scenario(sid, **kw))
  return sc


def _nan_state(sid):
  sc = _proto(sid)
  sc.tracks[1].states[20].center_x = float("nan")
  return sc.SerializeToString()


def _inf_map_point(sid):
  sc = _proto(sid)
  edge = next(mf for mf in sc.map_features if mf.id == dp.ROAD_EDGE_ID)
  edge.road_edge.polyline[3].y = float("inf")
  return sc.SerializeToString()


def _cfg():
  c = default_data_config()
  c.max_agents, c.max_map_tokens, c.max_edge_points, c.max_lane_points, c.max_signal_lanes = 8, 64, 32, 32, 4
  return c


def test_non_finite_scenarios_are_skipped_and_named(tmp_path):
  (tmp_path / "in").mkdir()
  src = tmp_path / "in" / "a.tfrecord"
  tfrecord.write_tfrecord(src, [dp.make_scenario("ok0"), _nan_state("nanstate"), _inf_map_point("infmap"),
                                dp.make_scenario("ok3")])
  man = pp.preprocess(str(tmp_path / "in"), str(tmp_path / "out"), _cfg(), progress=False)
  assert (man["scenarios"], man["skipped"], man["failed_shards"]) == (2, 2, 0)
  assert man["scenario_ids"] == ["ok0", "", "", "ok3"]
  e1, e2 = man["errors"]
  assert f"{src} record 1: scenario nanstate: field tracks[1].states[20].center_x is nan" in e1
  assert f"{src} record 2: scenario infmap: field map_features (id {dp.ROAD_EDGE_ID}).road_edge point 3 y is inf" in e2
  with open(tmp_path / "out" / pp.MANIFEST) as f:
    assert json.load(f)["errors"] == man["errors"]
  assert "skipped: " + e1 in pp.format_summary(man)
  shard = str(tmp_path / "out" / ("a.tfrecord" + cache.SHARD_SUFFIX))
  scenes = [cache.decode_scene(r) for r in cache.read_shard(shard)]
  assert len(scenes) == 2 and all(np.isfinite(s.agent_xyz).all() for s in scenes)


def test_nan_at_an_invalid_step_is_ignored():
  sc = _proto("gap", invalid_track=3)  # track 3 is valid only at steps 5..10
  sc.tracks[3].states[50].center_x = float("nan")
  parsed = scn.parse_scenario(sc.SerializeToString())
  scene = pp.scene_from_scenario(parsed, _cfg())
  assert np.isfinite(scene.agent_xyz).all()


def test_metrics_refuse_non_finite_inputs():
  from decompgail_jax.metrics import evaluate as ev
  from decompgail_jax.metrics.scenes import scene_for_metrics
  from decompgail_jax.metrics.wosac import Rollouts

  scene = scene_for_metrics(scn.parse_scenario(dp.make_scenario("m")))
  A = scene.agent_mask.shape[0]
  zeros = np.zeros((2, A, 80), np.float32)
  good = Rollouts(x=zeros, y=zeros, z=zeros, heading=zeros)
  bad_x = zeros.copy()
  bad_x[1, 0, 7] = np.nan
  with pytest.raises(UserError) as e:
    ev.evaluate_rollouts([scene], [Rollouts(x=bad_x, y=zeros, z=zeros, heading=zeros)], scenario_ids=["m"])
  assert str(e.value) == "scenario m: rollout field x is non-finite (rollout 1, agent slot 0, step 7)"
  xyz = np.array(scene.agent_xyz)
  xyz[0, 3, 1] = np.inf
  with pytest.raises(UserError, match=r"^scenario m: scene field agent_xyz has non-finite values"):
    ev.evaluate_rollouts([scene.replace(agent_xyz=xyz)], [good], scenario_ids=["m"])


# ----------------------------------------------------------------------------------------------
# 3. Damaged TFRecords: the reader re-synchronises after a damaged length and says what it lost.

def _ten_records(tmp_path):
  (tmp_path / "in").mkdir()
  recs = [dp.make_scenario(f"r{i}", shift=float(i)) for i in range(10)]
  path = tmp_path / "in" / "ten.tfrecord"
  tfrecord.write_tfrecord(path, recs)
  offsets = np.cumsum([0] + [16 + len(r) for r in recs]).tolist()
  return str(path), recs, offsets


def _xor(path, offset, mask=0x80):
  with open(path, "r+b") as f:
    f.seek(offset)
    b = f.read(1)
    f.seek(offset)
    f.write(bytes([b[0] ^ mask]))


def test_damaged_length_loses_only_that_record(tmp_path):
  path, recs, off = _ten_records(tmp_path)
  _xor(path, off[5] + 1)  # record 5's length: its CRC fails, the framing is lost
  _xor(path, off[6] + 40)  # and a byte of record 6's payload: a data-CRC error of its own
  before = _snapshot(tmp_path / "in")
  assert pp.count_records(path) == 10
  man = pp.preprocess(str(tmp_path / "in"), str(tmp_path / "out"), _cfg(), progress=False)
  assert (man["scenarios"], man["skipped"]) == (8, 2)
  assert man["scenario_ids"] == [f"r{i}" for i in range(5)] + ["", ""] + [f"r{i}" for i in range(7, 10)]
  assert man["unread_bytes"] == man["shards"][0]["unread_bytes"] == 16 * 2 + len(recs[5]) + len(recs[6])
  assert man["errors"][0] == (f"{path}: corrupt record at byte offset {off[5]}: length CRC mismatch; "
                              f"{off[6] - off[5]} bytes not read, up to the next intact record at byte offset {off[6]}")
  assert man["errors"][1] == f"{path}: corrupt record at byte offset {off[6]}: data CRC mismatch"
  assert f"damaged input: {man['unread_bytes']} bytes of corrupt records were not read" in pp.format_summary(man)
  assert _snapshot(tmp_path / "in") == before


def test_truncated_file_reports_the_lost_tail(tmp_path):
  path, recs, off = _ten_records(tmp_path)
  cut = off[5] + 12 + len(recs[5]) // 2  # mid-payload of record 5: records 5..9 are gone
  os.truncate(path, cut)
  slots = list(tfrecord.read_tfrecord_resilient(path))
  assert [d is not None for _, d, _ in slots] == [True] * 5 + [False]
  err = slots[-1][2]
  assert err.unread == cut - off[5] and err.resume is None
  assert str(err).endswith(f"byte offset {off[5]}: truncated record (expected {len(recs[5]) + 4} bytes after the "
                           f"header, got {cut - off[5] - 12}); the remaining {cut - off[5]} bytes of the file were "
                           f"not read (no intact record follows)")
  assert pp.count_records(path) == 6


def test_garbage_between_records_is_skipped(tmp_path):
  path, recs, off = _ten_records(tmp_path)
  with open(path, "rb") as f:
    data = f.read()
  junk = bytes(np.random.default_rng(1).integers(0, 256, 1000, dtype=np.uint8))
  with open(path, "wb") as f:
    f.write(data[:off[3]] + junk + data[off[3]:])
  slots = list(tfrecord.read_tfrecord_resilient(path))
  assert [d for _, d, _ in slots if d is not None] == recs
  assert len(slots) == 11 and slots[3][2].unread == 1000 and slots[3][2].resume == off[3] + 1000


# ----------------------------------------------------------------------------------------------
# 4. Bad rollout files: one reader (submission.load_rollouts_npz) for every command.

def _rollout_npz(path, S=1, R=2, A=3, T=80):
  x = np.random.default_rng(0).normal(size=(S, R, A, T)).astype(np.float32)
  np.savez(path, x=x, y=x + 1, z=np.zeros_like(x), heading=np.zeros_like(x),
           object_id=np.tile(np.arange(A, dtype=np.int64), (S, 1)), scenario_id=np.array([f"s{i}" for i in range(S)]))
  return str(path)


def test_rollouts_with_79_steps_are_refused_by_every_reader(tmp_path):
  from decompgail_jax import submission
  from decompgail_jax.metrics import io as mio
  from decompgail_jax.viz import trajectories as tj

  p = _rollout_npz(tmp_path / "r79.npz", T=79)
  for load in (submission.load_rollouts_npz, mio.read_rollouts, tj.load_rollouts):
    with pytest.raises(UserError) as e:
      load(p)
    assert str(e.value) == (f"{p}: field x has 79 steps on its time axis (shape [1, 2, 3, 79]), want 80 "
                            "(8 s at 10 Hz after the current step)")
  good = _rollout_npz(tmp_path / "r80.npz")
  assert tj.load_rollouts(good).x.shape == (1, 2, 3, 80)


def test_damaged_rollout_zip_names_file_and_field(tmp_path):
  from decompgail_jax import submission

  p = _rollout_npz(tmp_path / "r.npz")
  with zipfile.ZipFile(p) as zf:
    info = zf.getinfo("y.npy")
  with open(p, "rb") as f:
    data = bytearray(f.read())
  # A byte of y's array data (stored uncompressed after its local header and its .npy header):
  # the zip's CRC check fails when y is read.
  data[info.header_offset + 30 + len("y.npy") + 200] ^= 0xFF
  bad = tmp_path / "bad.npz"
  bad.write_bytes(bytes(data))
  with pytest.raises(UserError) as e:
    submission.load_rollouts_npz(str(bad))
  assert str(e.value).startswith(f"{bad}: field y cannot be read, the file is damaged or truncated (BadZipFile")
  assert "\n" not in str(e.value)
  cut = tmp_path / "cut.npz"
  cut.write_bytes(bytes(data[:len(data) // 2]))  # the zip directory at the end is gone
  with pytest.raises(UserError, match=rf"^{cut}: not a rollouts .npz \(BadZipFile"):
    submission.load_rollouts_npz(str(cut))


def test_bin_evaluate_and_visualize_on_bad_rollouts(tmp_path):
  scen = tmp_path / "s.tfrecord"
  tfrecord.write_tfrecord(scen, [dp.make_scenario("s0")])
  p = _rollout_npz(tmp_path / "r79.npz", T=79)
  before = _snapshot(tmp_path)
  r = _bin("evaluate", "--scenarios", scen, "--rollouts", p, "--json", tmp_path / "out.json")
  _one_line(r, p, "field x has 79 steps")
  garbage = tmp_path / "garbage.npz"
  garbage.write_bytes(b"PK\x03\x04" + b"\x00" * 100)
  r = _bin("visualize", "--rollouts", garbage, "--scenarios", scen, "--out", tmp_path / "viz")
  _one_line(r, garbage, "not a rollouts .npz")
  assert not os.path.exists(tmp_path / "out.json")
  assert {k: v for k, v in _snapshot(tmp_path).items() if k != "garbage.npz"} == before


# ----------------------------------------------------------------------------------------------
# 5. A damaged cache shard: one line naming the shard (and the record), from every reader.

def _cache(root, shards=2, n=4):
  from decompgail_jax.data.scene import dummy_scene
  root.mkdir(exist_ok=True)
  rng = np.random.default_rng(0)
  for k in range(shards):
    cache.write_shard(str(root / f"s{k}{cache.SHARD_SUFFIX}"),
                      [cache.encode_scene(dummy_scene(rng, num_real_agents=6)) for _ in range(n)])
  return root


def _flip_chunk(path):
  """Flips bytes inside the first Riegeli chunk (after the 64-byte file header): its hash check fails."""
  with open(path, "r+b") as f:
    f.seek(2000)
    b = f.read(16)
    f.seek(2000)
    f.write(bytes(x ^ 0xFF for x in b))


def test_truncated_shard_is_named(tmp_path):
  root = _cache(tmp_path / "c")
  bad = str(root / f"s1{cache.SHARD_SUFFIX}")
  os.truncate(bad, os.path.getsize(bad) // 2)
  for read in (lambda: cache.SceneDataSource(str(root)), lambda: cache.read_shard(bad)):
    with pytest.raises(UserError) as e:
      read()
    assert str(e.value) == (f"{bad}: is not a readable ArrayRecord shard (truncated or damaged); delete it and its "
                            ".done.json, then rerun bin/preprocess")


def test_corrupt_record_is_named_through_the_loader(tmp_path):
  from decompgail_jax.data.loader import SceneLoader

  root = _cache(tmp_path / "c")
  bad = str(root / f"s1{cache.SHARD_SUFFIX}")
  _flip_chunk(bad)
  src = cache.SceneDataSource(str(root))
  assert src.record_counts() == [4, 4] and src.locate(5) == (bad, 1)
  src[0]  # the intact shard still reads
  with pytest.raises(UserError, match=rf"^{bad}: record 0 is corrupt \(Corrupted Riegeli/records file: chunk data"):
    src[4]
  with pytest.raises(UserError, match=rf"^{bad}: record \d is corrupt"):  # through grain's read threads
    for _ in SceneLoader(str(root), 2, train=False, device_put=False, read_threads=2, device_prefetch=2):
      pass


def test_bin_build_vocab_on_a_corrupt_shard(tmp_path):
  root = _cache(tmp_path / "c", shards=1)
  bad = root / f"s0{cache.SHARD_SUFFIX}"
  _flip_chunk(bad)
  before = _snapshot(root)
  r = _bin("build_vocab", "--cache", root, "--output", tmp_path / "vocab.npz", "--eval-scenes", 1)
  _one_line(r, bad, "is corrupt")
  assert not os.path.exists(tmp_path / "vocab.npz") and _snapshot(root) == before


# ----------------------------------------------------------------------------------------------
# 6. --output that is an existing file.

def test_output_that_is_a_file(tmp_path):
  out = tmp_path / "taken"
  out.write_text("keep me\n")
  (tmp_path / "in").mkdir()
  tfrecord.write_tfrecord(tmp_path / "in" / "a.tfrecord", [dp.make_scenario("x")])
  with pytest.raises(UserError, match=rf"^{out}: the output exists and is not a folder"):
    pp.preprocess(str(tmp_path / "in"), str(out), _cfg(), progress=False)
  r = _bin("preprocess", "--input", tmp_path / "in", "--output", out, "--workers", 1)
  _one_line(r, out, "is a file")
  r = _bin("make_synthetic", "--output", out, "--num-scenarios", 1, "--seed", 0, "--quiet")
  _one_line(r, out, "not a directory")
  assert out.read_text() == "keep me\n" and sorted(os.listdir(tmp_path)) == ["in", "taken"]


# ----------------------------------------------------------------------------------------------
# 7. A full disk while preprocessing or writing TFRecords: one line, no half-written file, finished work kept.

def test_full_disk_during_preprocess_keeps_finished_shards(tmp_path, monkeypatch):
  from array_record.python import array_record_module

  (tmp_path / "in").mkdir()
  for k in range(2):
    tfrecord.write_tfrecord(tmp_path / "in" / f"s{k}.tfrecord", [dp.make_scenario(f"s{k}r{i}") for i in range(2)])
  out = tmp_path / "out"
  man = pp.preprocess(str(tmp_path / "in"), str(out), _cfg(), progress=False)
  os.remove(out / ("s1.tfrecord" + cache.SHARD_SUFFIX))  # shard 1 must be redone, shard 0 is finished
  before = _snapshot(out)
  real = array_record_module.ArrayRecordWriter

  class FullDisk:
    """Writes the first record, then the disk is full."""

    def __init__(self, path, options):
      self._w, self._n = real(path, options), 0

    def write(self, r):
      if self._n == 1:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
      self._w.write(r)
      self._n += 1

    def close(self):
      self._w.close()
  monkeypatch.setattr(array_record_module, "ArrayRecordWriter", FullDisk)
  with pytest.raises(UserError) as e:
    pp.preprocess(str(tmp_path / "in"), str(out), _cfg(), progress=False)
  shard1 = out / ("s1.tfrecord" + cache.SHARD_SUFFIX)
  assert str(e.value) == (f"{shard1}: no space left on device (finished shards are kept; free space and rerun "
                          "to resume)")
  assert not shard1.exists() and not glob.glob(str(out / ".*.tmp-*")) and not glob.glob(str(out / "*.tmp-*"))
  assert _snapshot(out) == before  # shard 0, its sidecar and the old manifest are untouched
  monkeypatch.undo()
  again = pp.preprocess(str(tmp_path / "in"), str(out), _cfg(), progress=False)
  assert again["reused"] == 1 and again["scenario_ids"] == man["scenario_ids"]


def test_full_disk_while_writing_a_tfrecord(tmp_path, monkeypatch):
  path = tmp_path / "a.tfrecord"
  tfrecord.write_tfrecord(path, [b"old"])

  def full(fd):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
  monkeypatch.setattr(tfrecord.os, "fsync", full)
  with pytest.raises(UserError, match=rf"^{path}: no space left on device"):
    tfrecord.write_tfrecord(path, [b"new"] * 3)
  monkeypatch.undo()
  assert list(tfrecord.read_tfrecord(path)) == [b"old"] and os.listdir(tmp_path) == ["a.tfrecord"]
