"""Batched, sharded, prefetched loading of cached scenes (Grain over ArrayRecord -> device arrays).

Training: a seed-deterministic shuffle that is reseeded every epoch (grain's per-epoch index
shuffle), the stream split across processes by striding (process p takes elements p, p + P, ...
of the shared global order, so processes are disjoint and see the same number of batches), fixed
batches with the remainder dropped. Evaluation: the cache in order, strided across processes,
the last batch padded with empty scenes and `mask` False, every process yielding the same number
of batches. Batches are stacked numpy scenes turned into global `jax.Array`s with
`jax.make_array_from_process_local_data` over a ('data',) mesh (batch dim sharded), with a
background thread keeping `device_prefetch` batches ready.
"""
from __future__ import annotations

import math
import queue
import threading
from typing import Iterator, Sequence

import flax.struct
import grain.python as grain
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from decompgail_jax.data.cache import SceneDataSource
from decompgail_jax.data.scene import Scene
from decompgail_jax.errors import UserError

# Fields padded with -1 (ids and polyline indices); everything else pads with zeros / False.
_MINUS_ONE = ("agent_id", "edge_poly", "lane_poly", "lane_id", "signal_lane_id", "scenario_index")


@flax.struct.dataclass
class Batch:
  """One batch. scene: `Scene` with a leading batch dim B on every field; mask: bool [B]
  (False for the padding scenes of the last evaluation batch; all True in training)."""
  scene: Scene
  mask: jnp.ndarray


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
  """[Scene] -> one Scene with a leading batch dim (numpy)."""
  return jax.tree.map(lambda *a: np.stack(a), *scenes)


def empty_scene_like(scene: Scene) -> Scene:
  """A padding scene: zeros / False, -1 for ids and polyline indices (so every mask is False)."""
  d = {k: (np.full_like(v, -1) if k in _MINUS_ONE else np.zeros_like(v)) for k, v in scene.to_dict().items()}
  return Scene.from_dict(d)


def data_mesh(devices=None) -> Mesh:
  """A 1-D ('data',) mesh over `devices` (default: all devices of all processes)."""
  devices = jax.devices() if devices is None else list(devices)
  return Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Batch dim sharded over 'data', the rest replicated."""
  return NamedSharding(mesh, PartitionSpec("data"))


def to_device(batch: Batch, sharding: NamedSharding) -> Batch:
  """Process-local numpy batch -> global jax arrays (the global batch is all processes' local batches)."""
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


class _Prefetcher:
  """Runs an iterator in a daemon thread, `depth` items ahead; re-raises its errors in the consumer."""

  _END = object()

  def __init__(self, it, depth: int):
    self._q = queue.Queue(maxsize=max(1, depth))
    self._stop = threading.Event()
    self._t = threading.Thread(target=self._run, args=(it,), daemon=True)
    self._t.start()

  def _put(self, item) -> bool:
    while not self._stop.is_set():
      try:
        self._q.put(item, timeout=0.1)
        return True
      except queue.Full:
        continue
    return False

  def _run(self, it):
    try:
      for item in it:
        if not self._put(item):
          return
      self._put(self._END)
    except BaseException as e:  # handed to the consumer
      self._put(e)

  def __iter__(self):
    try:
      while True:
        item = self._q.get()
        if item is self._END:
          return
        if isinstance(item, BaseException):
          raise item
        yield item
    finally:
      self.close()

  def close(self):
    self._stop.set()


class SceneLoader:
  """Iterable over `Batch`es of cached scenes.

  Args:
    source: a cache folder, a list of shard paths or a `SceneDataSource`.
    batch_size: the GLOBAL batch size (over all processes); each process loads batch_size /
      shard_count scenes per batch. Must be divisible by the mesh size when `device_put`.
    seed: shuffle seed (training; the same seed gives the same batches).
    train: True = shuffled, repeated for `num_epochs` (None: forever), remainder dropped;
      False = in order, one pass (`num_epochs` ignored), last batch padded with `mask` False.
    shard_options: a `grain.ShardOptions` (default `grain.ShardByJaxProcess()`): which process this
      is and how many there are. Pass `grain.ShardOptions(i, n)` to simulate process i of n.
    mesh: the ('data',) mesh for device batches (default `data_mesh()`).
    device_put: False yields process-local numpy batches (no JAX transfer).
    start_batch: skip this many batches (resuming a run at a known step).
    read_threads, read_buffer: grain ReadOptions (threads fetching and decoding records).
    device_prefetch: batches kept ready on device by a background thread.
    worker_count: grain worker processes (0: threads only).
  """

  def __init__(self, source, batch_size: int, *, seed: int = 0, train: bool = True, num_epochs: int | None = None,
               shard_options: grain.ShardOptions | None = None, mesh: Mesh | None = None, device_put: bool = True,
               start_batch: int = 0, read_threads: int = 4, read_buffer: int = 16, device_prefetch: int = 2,
               worker_count: int = 0):
    self.source = source if isinstance(source, SceneDataSource) else SceneDataSource(source)
    shard = shard_options or grain.ShardByJaxProcess()
    self.shard_index, self.shard_count = int(shard.shard_index), int(shard.shard_count)
    if batch_size <= 0 or batch_size % self.shard_count:
      raise UserError(f"loader: field batch_size={batch_size} is not a positive multiple of the {self.shard_count} processes")
    self.batch_size, self.local_batch_size = int(batch_size), int(batch_size) // self.shard_count
    self.train, self.seed, self.num_epochs = bool(train), int(seed), num_epochs
    self.device_put = bool(device_put)
    if self.device_put:
      self.mesh = mesh or data_mesh()
      if batch_size % self.mesh.size:
        raise UserError(f"loader: field batch_size={batch_size} is not divisible by the {self.mesh.size} devices of the mesh")
      self.sharding = batch_sharding(self.mesh)
    self.start_batch = int(start_batch)
    self.read_options = grain.ReadOptions(num_threads=int(read_threads), prefetch_buffer_size=int(read_buffer))
    self.device_prefetch, self.worker_count = int(device_prefetch), int(worker_count)
    n = len(self.source)
    if self.train:
      if n < self.batch_size:
        raise UserError(f"loader: the cache has {n} scenes, fewer than batch_size={batch_size}")
      self._num_batches = (n * num_epochs) // self.batch_size if num_epochs is not None else None
    else:
      self._num_batches = math.ceil(math.ceil(n / self.shard_count) / self.local_batch_size)
    self._template = None

  def __len__(self) -> int:
    """Batches one full iteration yields (training: per epoch when num_epochs is None)."""
    if self._num_batches is None:
      return len(self.source) // self.batch_size
    return max(self._num_batches - self.start_batch, 0)

  def _dataset(self) -> grain.MapDataset:
    ds = grain.MapDataset.source(self.source)
    if self.train:
      ds = ds.shuffle(seed=self.seed).repeat(self.num_epochs)  # reseeded every epoch
      if self._num_batches is not None:
        ds = ds[:self._num_batches * self.batch_size]
      ds = ds[self.shard_index::self.shard_count]
      ds = ds.batch(self.local_batch_size, drop_remainder=True, batch_fn=stack_scenes)
    else:
      ds = ds[self.shard_index::self.shard_count]
      ds = ds.batch(self.local_batch_size, drop_remainder=False, batch_fn=stack_scenes)
    if self.start_batch:
      ds = ds[self.start_batch:]
    return ds

  def _host_batches(self) -> Iterator[Batch]:
    it_ds = self._dataset().to_iter_dataset(self.read_options)
    if self.worker_count > 0:
      from absl import flags  # grain 0.2.x reads its absl flags in mp_prefetch (google/grain#1355)

      if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
      it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.worker_count))
    b_local, yielded = self.local_batch_size, 0
    it = iter(it_ds)
    try:
      for scene in it:
        b = scene.agent_mask.shape[0]
        mask = np.arange(b_local) < b
        if b < b_local:
          pad = empty_scene_like(jax.tree.map(lambda x: x[0], scene))
          scene = stack_scenes([jax.tree.map(lambda x, i=i: x[i], scene) for i in range(b)] + [pad] * (b_local - b))
        self._template = jax.tree.map(lambda x: x[0], scene)
        yielded += 1
        yield Batch(scene=scene, mask=mask)
    finally:
      close = getattr(it, "close", None)
      if close is not None:
        close()  # stops grain's threads / worker processes when the consumer stops early
    if not self.train:  # every process yields the same number of batches
      while yielded < len(self):
        pad = empty_scene_like(self._template if self._template is not None else self.source[0])
        yielded += 1
        yield Batch(scene=stack_scenes([pad] * b_local), mask=np.zeros(b_local, bool))

  def __iter__(self) -> Iterator[Batch]:
    it = self._host_batches()
    if self.device_put:
      it = (to_device(b, self.sharding) for b in it)
    if self.device_prefetch > 0:
      return iter(_Prefetcher(it, self.device_prefetch))
    return it
