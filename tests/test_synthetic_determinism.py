"""Synthetic WOMD world: same arguments give byte-identical shards, whatever the worker count."""
import os

import pytest

from decompgail_jax.data import tfrecord
from decompgail_jax.data.synthetic import generate
from decompgail_jax.errors import UserError


def _read(paths):
  return [open(p, "rb").read() for p in paths]


def test_same_seed_same_bytes_independent_of_workers(tmp_path):
  a = generate.write_dataset(str(tmp_path / "a"), 5, seed=11, shards=2, workers=1, progress=False)
  b = generate.write_dataset(str(tmp_path / "b"), 5, seed=11, shards=2, workers=2, progress=False, chunk=1)
  assert [os.path.basename(p) for p in a] == ["train.tfrecord-00000-of-00002", "train.tfrecord-00001-of-00002"]
  assert _read(a) == _read(b)
  # Shard k holds indices [k*N//K, (k+1)*N//K): 2 + 3 records.
  assert [len(list(tfrecord.read_tfrecord(p))) for p in a] == [2, 3]
  assert list(tfrecord.read_tfrecord(a[1]))[0] == generate.generate_scenario(11, 2, "train")
  assert not [f for f in os.listdir(tmp_path / "a") if ".tmp-" in f]


def test_other_seed_other_bytes(tmp_path):
  a = generate.generate_scenario(11, 0)
  assert generate.generate_scenario(11, 0) == a
  assert generate.generate_scenario(12, 0) != a
  assert generate.generate_scenario(11, 1) != a


@pytest.mark.parametrize("kw", [dict(num_scenarios=0), dict(shards=5), dict(split="dev"), dict(workers=0)])
def test_bad_arguments_are_user_errors(tmp_path, kw):
  args = dict(output=str(tmp_path / "x"), num_scenarios=2, seed=0, shards=1, split="train", workers=1)
  args.update(kw)
  with pytest.raises(UserError):
    generate.write_dataset(**args, progress=False)
