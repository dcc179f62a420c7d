"""Motion vocabulary: k-disks, stand-still token 0, save/load with a content hash."""
import dataclasses
import numpy as np
import pytest

from decompgail_jax.errors import UserError
from decompgail_jax.tokens import vocab as tv
from decompgail_jax.tokens.config import tokens_config


def _cfg(V=16):
  c = tokens_config()
  c.vocab_size = V
  return c


def test_kdisks_golden():
  # three groups of final poses along x: 0 (the stand-still seed), 1.0 and 1.02 m, and 3.0 m.
  seg = np.zeros((5, 6, 3), np.float32)
  seg[1:, :, 0] = np.array([1.0, 1.02, 3.0, 0.01])[:, None] * np.linspace(0, 1, 6)
  tok, cnt = tv.kdisks(seg, (4.8, 2.0), 10, 0.05, np.random.default_rng(0))
  # disk 0 = {0 m, 0.01 m} (mean corner distance 0.01 <= 0.05); then {1.0, 1.02} and {3.0} in random order
  assert len(tok) == 3
  assert cnt[0] == 2 and sorted(cnt[1:]) == [1, 2]
  np.testing.assert_allclose(tok[0, -1, 0], 0.005, atol=1e-6)  # mean of 0 and 0.01
  assert sorted(np.round(tok[1:, -1, 0], 3)) == [1.01, 3.0]


def test_stand_still_is_token_zero_and_tokens_are_distinct():
  v = tv.synthetic_vocab(_cfg(64), 2000)
  assert v.traj.shape == (3, 64, 6, 3)
  assert np.abs(v.traj[:, 0]).max() < 0.05  # every type's token 0 is (nearly) motionless
  assert np.all(v.traj[:, :, 0] == 0)  # pose 0 is the origin
  for k in range(3):
    b = v.boxes[k, :, -1].reshape(64, 1, 4, 2)
    d = np.sqrt(((b - b.transpose(1, 0, 2, 3)) ** 2).sum(-1)).mean(-1) + np.eye(64) * 1e9
    assert d.min() > 0.02  # k-disk centres are separated


def test_seeded_and_hash_round_trip(tmp_path):
  a, b = tv.synthetic_vocab(_cfg(), 1000), tv.synthetic_vocab(_cfg(), 1000)
  np.testing.assert_array_equal(a.traj, b.traj)
  assert a.content_hash == b.content_hash and len(a.content_hash) == 16
  p = str(tmp_path / "v.npz")
  tv.save_vocab(a, p)
  c = tv.load_vocab(p)
  np.testing.assert_array_equal(c.traj, a.traj)
  assert c.content_hash == a.content_hash
  z = dict(np.load(p))
  z["traj"] = z["traj"] + 1e-3
  np.savez(str(tmp_path / "bad.npz"), **z)
  with pytest.raises(UserError, match="content_hash"):
    tv.load_vocab(str(tmp_path / "bad.npz"))
  with pytest.raises(FileNotFoundError):
    tv.load_vocab(str(tmp_path / "missing.npz"))


def test_collect_segments_local_frame_and_heading_cleaning():
  T = 31
  t = np.arange(T) * 0.1
  xy = np.stack([100 + 10 * t * np.cos(1.0), -50 + 10 * t * np.sin(1.0)], -1)[None]
  head = np.full((1, T), 1.0, np.float32)
  head[0, 12] = 1.0 + np.pi  # a flip (> 1.5 rad) is copied over from step 11
  valid = np.ones((1, T), bool)
  cfg = _cfg()
  cfg.min_valid_steps = 30
  seg = tv.collect_segments(xy, head, valid, np.array([0]), cfg)
  assert [len(s) for s in seg] == [6, 0, 0]  # starts 0, 5, ..., 25
  # 10 m/s along the heading: pose j at (1.0 j, 0) in the snippet's frame, heading 0
  np.testing.assert_allclose(seg[0][:, :, 0], np.tile(np.arange(6) * 1.0, (6, 1)), atol=1e-4)
  np.testing.assert_allclose(seg[0][:, :, 1:], 0.0, atol=1e-4)
  h = tv.clean_heading_np(head, valid, 1.5)
  assert h[0, 12] == np.float32(1.0)


def test_fill_when_data_are_scarce():
  segs = [tv.kinematic_segments(np.random.default_rng(0), 5, k) for k in range(3)]
  v = tv.build_vocab(segs, _cfg(32))
  assert v.traj.shape == (3, 32, 6, 3)
  assert (v.counts[:, 6:] == 0).all() and (v.counts[:, 0] >= 1).all()


def test_map_templates_round_trip_and_enter_the_hash(tmp_path):
  """A vocabulary may carry SMART's map templates (CAT-K import); without them the hash is unchanged."""
  from decompgail_jax.tokens.map_templates import arc_templates
  a = tv.synthetic_vocab(_cfg(), 1000)
  t = dataclasses.replace(a, map_templates=arc_templates())
  assert t.content_hash != a.content_hash
  p = str(tmp_path / "t.npz")
  tv.save_vocab(t, p)
  back = tv.load_vocab(p)
  np.testing.assert_array_equal(back.map_templates, t.map_templates)
  assert back.content_hash == t.content_hash
  tv.save_vocab(a, str(tmp_path / "a.npz"))
  assert tv.load_vocab(str(tmp_path / "a.npz")).map_templates is None
  z = dict(np.load(p))
  z["map_templates"] = z["map_templates"][:, :5]
  np.savez(str(tmp_path / "bad.npz"), **z)
  with pytest.raises(UserError, match="map_templates"):
    tv.load_vocab(str(tmp_path / "bad.npz"))
