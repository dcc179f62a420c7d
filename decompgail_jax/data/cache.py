"""The preprocessed cache on disk: `Scene` <-> record bytes, ArrayRecord shards, a Grain data source.

Record format (deterministic bytes, no pickle): b"DGSC" | uint32 header length | JSON header
[[field, dtype, shape], ...] in `Scene` field order | the fields' raw C-order little-endian bytes,
concatenated. Shards are ArrayRecord files (`*.arrayrecord`, one record per chunk so random
access reads one record; zstd compresses the padding away). A damaged shard (truncated, a chunk whose
hash fails) is a one-line UserError naming the shard and the record, from every reader.
"""
from __future__ import annotations

import dataclasses
import errno
import glob
import json
import os
import struct
from typing import Iterable, Sequence

import numpy as np

from decompgail_jax.data.scene import Scene
from decompgail_jax.errors import UserError

MAGIC = b"DGSC"
SHARD_SUFFIX = ".arrayrecord"
DEFAULT_WRITER_OPTIONS = "group_size:1,zstd:3"
_FIELDS = tuple(f.name for f in dataclasses.fields(Scene))


def encode_scene(scene: Scene) -> bytes:
  """Serialises one unbatched numpy `Scene` (every field an array) to record bytes."""
  header, bufs = [], []
  for name in _FIELDS:
    a = np.asarray(getattr(scene, name))
    if a.dtype.byteorder == ">":
      a = a.astype(a.dtype.newbyteorder("<"))
    header.append([name, a.dtype.str, list(a.shape)])
    bufs.append(a.tobytes(order="C"))
  h = json.dumps(header, separators=(",", ":")).encode()
  return b"".join([MAGIC, struct.pack("<I", len(h)), h] + bufs)


def decode_scene(data: bytes, source: str = "<record>") -> Scene:
  """Record bytes -> `Scene` of numpy arrays (read-only views into `data`)."""
  data = memoryview(data)
  if bytes(data[:4]) != MAGIC or len(data) < 8:
    raise UserError(f"{source}: not a decompgail_jax scene record (bad magic)")
  (hlen,) = struct.unpack("<I", data[4:8])
  try:
    header = json.loads(bytes(data[8:8 + hlen]))
  except ValueError:
    raise UserError(f"{source}: scene record has a corrupt header") from None
  out, off = {}, 8 + hlen
  for name, dtype, shape in header:
    dt = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if off + n > len(data):
      raise UserError(f"{source}: scene record is truncated in field {name}")
    out[name] = np.frombuffer(data[off:off + n], dt).reshape(tuple(shape))
    off += n
  missing = [f for f in _FIELDS if f not in out]
  if missing:
    raise UserError(f"{source}: scene record lacks field {missing[0]}")
  return Scene.from_dict(out)


def shard_temp_path(path: str) -> str:
  """The temporary name a shard is written under before its rename (`.NAME.tmp-PID`, same folder)."""
  d, base = os.path.split(os.path.abspath(path))
  return os.path.join(d, f".{base}.tmp-{os.getpid()}")


def write_shard(path: str, records: Iterable[bytes], options: str = DEFAULT_WRITER_OPTIONS) -> int:
  """Streams record bytes into an ArrayRecord file atomically (temp name + rename); returns the count."""
  from array_record.python import array_record_module

  tmp = shard_temp_path(path)
  n = 0
  try:
    w = array_record_module.ArrayRecordWriter(tmp, options)
    try:
      for r in records:
        w.write(r)
        n += 1
    finally:
      w.close()
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except RuntimeError as e:  # the C++ writer reports a full disk as a RuntimeError
    if "No space left on device" in str(e):
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path) from None
    raise
  finally:
    if os.path.exists(tmp):  # never leave a half-written shard behind (not even under the temp name)
      os.remove(tmp)
  return n


_REBUILD = "delete it and its .done.json, then rerun bin/preprocess"


def _damaged(path: str, e: BaseException, what: str = "is not a readable ArrayRecord shard") -> UserError:
  """The one line for a shard the ArrayRecord / Riegeli reader refused (truncated, bad chunk hash)."""
  why = " ".join(str(e).split()) or "truncated or damaged"
  return UserError(f"{path}: {what} ({why}); {_REBUILD}")


def _open_reader(path: str):
  from array_record.python import array_record_module

  try:
    r = array_record_module.ArrayRecordReader(path)
  except RuntimeError as e:
    raise _damaged(path, e) from None
  if not r.ok():  # a truncated file opens "not ok" (no footer); close() then raises an empty RuntimeError
    try:
      r.close()
    except RuntimeError as e:
      raise _damaged(path, e) from None
    raise _damaged(path, RuntimeError(""))
  return r


def read_shard(path: str) -> list[bytes]:
  """All record bytes of one ArrayRecord shard, in order."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such shard")
  r = _open_reader(path)
  try:
    return list(r.read_all())
  except RuntimeError as e:
    raise _damaged(path, e, "has a corrupt record") from None
  finally:
    r.close()


def shard_paths(cache_dir_or_paths: str | Sequence[str]) -> list[str]:
  """The shard files of a cache folder (sorted, from its manifest when there is one), or the given list."""
  if not isinstance(cache_dir_or_paths, (str, os.PathLike)):
    paths = [os.fspath(p) for p in cache_dir_or_paths]
  elif os.path.isdir(cache_dir_or_paths):
    d = os.fspath(cache_dir_or_paths)
    man = os.path.join(d, "manifest.json")
    if os.path.isfile(man):
      with open(man) as f:
        shards = json.load(f).get("shards", [])
      paths = [os.path.join(d, s["output"]) for s in shards if s.get("done") and s.get("scenarios", 0) > 0]
    else:
      paths = sorted(glob.glob(os.path.join(d, "*" + SHARD_SUFFIX)))
  else:
    paths = sorted(glob.glob(os.fspath(cache_dir_or_paths)))
  if not paths:
    raise UserError(f"{cache_dir_or_paths}: no {SHARD_SUFFIX} shards found")
  for p in paths:
    if not os.path.isfile(p):
      raise FileNotFoundError(f"{p}: no such shard")
  return paths


class SceneDataSource:
  """A grain random-access data source (the `RandomAccessDataSource` protocol: `len`, `src[i]`) of
  the scenes of ArrayRecord shards: `src[i] -> Scene` (numpy).

  Record i is the i-th record of the shards concatenated in the given order. Picklable (grain
  worker processes reopen the files).
  """

  def __init__(self, cache_dir_or_paths: str | Sequence[str]):
    import grain.python as grain  # lazy: preprocessing workers do not need grain

    self._paths = shard_paths(cache_dir_or_paths)
    self._counts = None  # records per shard, counted when an error must name its shard
    try:
      self._src = grain.ArrayRecordDataSource(self._paths)
    except RuntimeError:
      self.record_counts()  # names the shard that cannot be opened
      raise

  @property
  def paths(self) -> list[str]:
    return list(self._paths)

  def __len__(self) -> int:
    return len(self._src)

  def record_counts(self) -> list[int]:
    """Records per shard (opening each shard: a damaged one is a one-line UserError naming it)."""
    if self._counts is None:
      counts = []
      for p in self._paths:
        r = _open_reader(p)
        try:
          counts.append(int(r.num_records()))
        finally:
          r.close()
      self._counts = counts
    return list(self._counts)

  def locate(self, index: int) -> tuple[str, int]:
    """(shard path, record index in that shard) of global record `index`."""
    index = int(index)
    for p, n in zip(self._paths, self.record_counts()):
      if index < n:
        return p, index
      index -= n
    raise IndexError(f"cache record {index} is past the end")

  def __getitem__(self, index) -> Scene:
    try:
      data = self._src[index]
    except RuntimeError as e:  # Riegeli: a chunk hash mismatch or a truncated chunk
      path, j = self.locate(index)
      raise _damaged(path, e, f"record {j} is corrupt") from None
    try:
      return decode_scene(data, source=f"cache record {int(index)}")
    except UserError as e:
      path, j = self.locate(index)
      raise UserError(f"{path}: record {j}: {str(e).split(': ', 1)[-1]}; {_REBUILD}") from None

  def __repr__(self) -> str:
    return f"SceneDataSource({len(self._paths)} shards, {len(self)} scenes)"
