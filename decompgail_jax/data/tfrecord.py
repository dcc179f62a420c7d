"""TFRecord framing (the WOMD file format) without TensorFlow.

Each record is: uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data),
little endian. Both CRCs are verified on read; a bad CRC or a truncated record raises
`CorruptRecordError` naming the file and the byte offset of the record. `read_tfrecord_resilient`
skips damaged records instead, re-synchronising after a damaged header, and says how much it lost.
"""
from __future__ import annotations

import errno
import os
import struct
from typing import BinaryIO, Iterator

import google_crc32c
import numpy as np

from decompgail_jax.errors import CorruptRecordError, UserError

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  crc = google_crc32c.value(data)
  return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
  header = struct.pack("<Q", len(data))
  return (header + struct.pack("<I", masked_crc32c(header)) + data
          + struct.pack("<I", masked_crc32c(data)))


def write_tfrecord(path: str | os.PathLike, records) -> int:
  """Writes `records` (an iterable of bytes) atomically: to `path.tmp`, then renamed. Returns the count.
  A full disk is a one-line UserError; the temp file is removed on any failure."""
  path = os.fspath(path)
  tmp = f"{path}.tmp-{os.getpid()}"
  n = 0
  try:
    with open(tmp, "wb") as f:
      for rec in records:
        f.write(encode_record(rec))
        n += 1
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except OSError as e:
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
      raise UserError(f"{path}: no space left on device (nothing was written under this name)") from None
    raise
  finally:
    if os.path.exists(tmp):  # a failed write leaves no half-written file behind
      os.remove(tmp)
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


class SkippedRecordError(CorruptRecordError):
  """A damaged record the resilient reader skipped: `unread` bytes from `offset` were not read;
  reading went on at byte `resume` (None: nothing intact follows, the rest of the file is lost)."""

  def __init__(self, path: str, offset: int, what: str, unread: int, resume: int | None, say_bytes: bool = True):
    self.unread, self.resume = int(unread), resume
    if say_bytes:
      what += (f"; {unread} bytes not read, up to the next intact record at byte offset {resume}" if resume is not None
               else f"; the remaining {unread} bytes of the file were not read (no intact record follows)")
    super().__init__(path, offset, what)


def _next_intact(f: BinaryIO, start: int, size: int, chunk: int = 1 << 24) -> int | None:
  """The offset of the first record at or after `start` whose framing holds: its length CRC, and
  its data CRC or the next record's length CRC (so a damaged record there still counts as one).

  After a damaged length the framing is lost; scanning for the next record saves the rest of the
  file. Candidates are the positions whose 8-byte length fits in the file (numpy, one strided view
  per alignment); two CRCs must then match (by chance: about 2**-64)."""
  pos = start
  while pos + 16 <= size:
    f.seek(pos)
    buf = f.read(min(chunk, size - pos))
    n = len(buf) - 11  # positions with a whole header inside buf
    if n <= 0:
      return None
    fits = np.uint64(size - pos - 16)
    cands = []
    for k in range(8):
      m = (len(buf) - k) // 8
      lengths = np.frombuffer(buf, "<u8", count=m, offset=k)
      at = k + 8 * np.flatnonzero(lengths <= fits)
      cands.append(at[at < n])
    for p in np.sort(np.concatenate(cands)).tolist():
      (length,), (crc,) = struct.unpack("<Q", buf[p:p + 8]), struct.unpack("<I", buf[p + 8:p + 12])
      if pos + p + 16 + length > size or masked_crc32c(buf[p:p + 8]) != crc:
        continue
      f.seek(pos + p + 12)
      body = f.read(length + 4)
      end = pos + p + 16 + length
      if (masked_crc32c(body[:length]) == struct.unpack("<I", body[length:])[0]
          or end == size or _length_crc_holds(f, end)):
        return pos + p
    pos += n
  return None


def _length_crc_holds(f: BinaryIO, offset: int) -> bool:
  f.seek(offset)
  header = f.read(12)
  return len(header) == 12 and masked_crc32c(header[:8]) == struct.unpack("<I", header[8:])[0]


def _header(f: BinaryIO, offset: int, size: int) -> tuple[int | None, str | None]:
  """(payload length, None) of an intact header at `offset`, else (None, what is wrong)."""
  f.seek(offset)
  header = f.read(12)
  if len(header) < 12:
    return None, f"truncated header ({len(header)} of 12 bytes)"
  (length,), (crc,) = struct.unpack("<Q", header[:8]), struct.unpack("<I", header[8:])
  if masked_crc32c(header[:8]) != crc:
    return None, "length CRC mismatch"
  if offset + 16 + length > size:
    return None, f"truncated record (expected {length + 4} bytes after the header, got {size - offset - 12})"
  return length, None


def record_slots(path: str | os.PathLike):
  """Yields (offset, payload length, error or None) for every slot `read_tfrecord_resilient` yields,
  from the headers alone (a data-CRC error is not seen here, but takes one slot either way)."""
  path = os.fspath(path)
  size = os.path.getsize(path)
  with open(path, "rb") as f:
    offset = 0
    while offset < size:
      length, what = _header(f, offset, size)
      if what is None:
        yield offset, length, None
        offset += 16 + length
        continue
      resume = _next_intact(f, offset + 1, size)
      yield offset, None, SkippedRecordError(path, offset, what, (size if resume is None else resume) - offset, resume)
      if resume is None:
        return
      offset = resume


def read_tfrecord_resilient(path: str | os.PathLike):
  """Yields (offset, payload or None, error or None) for every record slot of a TFRecord file.

  A data-CRC error skips just that record. A damaged header (length CRC, truncation) loses the
  framing: the reader skips to the next intact record (`_next_intact`) and goes on; the error
  (`SkippedRecordError`) says how many bytes were not read, and whether anything followed.
  """
  path = os.fspath(path)
  with open(path, "rb") as f:
    for offset, length, err in record_slots(path):
      if err is not None:
        yield offset, None, err
        continue
      f.seek(offset + 12)
      body = f.read(length + 4)
      data = body[:length]
      if masked_crc32c(data) != struct.unpack("<I", body[length:])[0]:
        yield offset, None, SkippedRecordError(path, offset, "data CRC mismatch", 16 + length, offset + 16 + length,
                                               say_bytes=False)
        continue
      yield offset, data, None
