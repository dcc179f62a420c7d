"""TFRecord framing: round trip, CRC errors with byte offsets, truncation, resilient reading."""
import os

import pytest

from decompgail_jax.data import tfrecord
from decompgail_jax.data.preprocess import count_records
from decompgail_jax.errors import CorruptRecordError

RECORDS = [b"", b"hello", bytes(range(256)) * 3]


def _write(tmp_path, records=RECORDS):
  path = tmp_path / "x.tfrecord"
  assert tfrecord.write_tfrecord(path, records) == len(records)
  return str(path)


def test_round_trip_and_framing_size(tmp_path):
  path = _write(tmp_path)
  assert list(tfrecord.read_tfrecord(path)) == RECORDS
  # Each record is 8 (length) + 4 (length CRC) + payload + 4 (data CRC) bytes.
  assert os.path.getsize(path) == sum(16 + len(r) for r in RECORDS)
  assert count_records(path) == 3
  assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]  # written atomically


def test_flipped_data_byte_names_file_and_offset(tmp_path):
  path = _write(tmp_path)
  off = 16 + len(RECORDS[0])  # the second record starts after the first one's 16 framing bytes
  with open(path, "r+b") as f:
    f.seek(off + 12 + 2)  # a byte inside b"hello"
    b = f.read(1)
    f.seek(off + 12 + 2)
    f.write(bytes([b[0] ^ 0x01]))
  with pytest.raises(CorruptRecordError) as e:
    list(tfrecord.read_tfrecord(path))
  assert e.value.offset == off == 16
  assert str(e.value) == f"{path}: corrupt record at byte offset 16: data CRC mismatch"
  # The resilient reader skips just that record and goes on; the header scan counts 3 slots.
  out = list(tfrecord.read_tfrecord_resilient(path))
  assert [d for _, d, _ in out] == [RECORDS[0], None, RECORDS[2]]
  assert out[1][2].offset == 16
  assert count_records(path) == 3


def test_flipped_length_byte(tmp_path):
  path = _write(tmp_path)
  off = 16 + 16 + len(RECORDS[1])  # third record: 16 + 21 = 37
  with open(path, "r+b") as f:
    f.seek(off)
    b = f.read(1)
    f.seek(off)
    f.write(bytes([b[0] ^ 0x80]))
  with pytest.raises(CorruptRecordError, match=r"byte offset 37: length CRC mismatch"):
    list(tfrecord.read_tfrecord(path))
  assert count_records(path) == len(list(tfrecord.read_tfrecord_resilient(path))) == 3


def test_truncated_file_is_reported(tmp_path):
  path = _write(tmp_path)
  size = os.path.getsize(path)
  with open(path, "r+b") as f:
    f.truncate(size - 3)
  with pytest.raises(CorruptRecordError, match=r"byte offset 37: truncated record"):
    list(tfrecord.read_tfrecord(path))
  with open(path, "r+b") as f:
    f.truncate(16 + 5)  # 5 bytes into the second header
  with pytest.raises(CorruptRecordError, match=r"byte offset 16: truncated header \(5 of 12 bytes\)"):
    list(tfrecord.read_tfrecord(path))
  assert count_records(path) == len(list(tfrecord.read_tfrecord_resilient(path))) == 2


def test_missing_file(tmp_path):
  with pytest.raises(FileNotFoundError, match="no such file"):
    list(tfrecord.read_tfrecord(tmp_path / "nope"))
