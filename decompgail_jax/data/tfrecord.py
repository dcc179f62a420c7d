"""TFRecord framing (the WOMD file format) without TensorFlow.

Each record is: uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data),
little endian. Both CRCs are verified on read; a bad CRC or a truncated record raises
`CorruptRecordError` naming the file and the byte offset of the record.
"""
from __future__ import annotations

import os
import struct
from typing import BinaryIO, Iterator

import google_crc32c

from decompgail_jax.errors import CorruptRecordError

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  crc = google_crc32c.value(data)
  return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
  header = struct.pack("<Q", len(data))
  return (header + struct.pack("<I", masked_crc32c(header)) + data
          + struct.pack("<I", masked_crc32c(data)))


def write_tfrecord(path: str | os.PathLike, records) -> int:
  """Writes `records` (an iterable of bytes) atomically: to `path.tmp`, then renamed. Returns the count."""
  path = os.fspath(path)
  tmp = f"{path}.tmp-{os.getpid()}"
  n = 0
  with open(tmp, "wb") as f:
    for rec in records:
      f.write(encode_record(rec))
      n += 1
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  return n


def iter_records(f: BinaryIO, path: str = "<stream>", verify: bool = True) -> Iterator[tuple[int, bytes]]:
  """Yields (byte offset, payload) for every record of an open binary file."""
  offset = 0
  while True:
    header = f.read(12)
    if not header:
      return
    if len(header) < 12:
      raise CorruptRecordError(path, offset, f"truncated header ({len(header)} of 12 bytes)")
    (length,) = struct.unpack("<Q", header[:8])
    (len_crc,) = struct.unpack("<I", header[8:])
    if verify and masked_crc32c(header[:8]) != len_crc:
      raise CorruptRecordError(path, offset, "length CRC mismatch")
    body = f.read(length + 4)
    if len(body) < length + 4:
      raise CorruptRecordError(path, offset, f"truncated record (expected {length + 4} bytes after the header, got {len(body)})")
    data = body[:length]
    (data_crc,) = struct.unpack("<I", body[length:])
    if verify and masked_crc32c(data) != data_crc:
      raise CorruptRecordError(path, offset, "data CRC mismatch")
    yield offset, data
    offset += 12 + length + 4


def read_tfrecord(path: str | os.PathLike, verify: bool = True) -> Iterator[bytes]:
  """Yields the payload of every record of a TFRecord file (uncompressed, as WOMD ships)."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such file")
  with open(path, "rb") as f:
    for _, data in iter_records(f, path, verify):
      yield data


def read_tfrecord_resilient(path: str | os.PathLike):
  """Yields (offset, payload or None, error or None); stops after the first framing error.

  After a corrupt length the rest of the file cannot be re-synchronised, so the
  reader reports the error once and stops; a data-CRC error skips just that record.
  """
  path = os.fspath(path)
  with open(path, "rb") as f:
    offset = 0
    while True:
      f.seek(offset)
      try:
        it = iter_records(f, path)
        off, data = next(it)
        yield off + offset, data, None
        offset = f.tell()
      except StopIteration:
        return
      except CorruptRecordError as e:
        err = CorruptRecordError(path, offset, e.what)
        if e.what == "data CRC mismatch":
          # The length was intact: skip exactly this record and go on.
          f.seek(offset)
          (length,) = struct.unpack("<Q", f.read(8))
          yield offset, None, err
          offset += 12 + length + 4
          continue
        yield offset, None, err
        return
