"""The device mesh: one `('data',)` axis over every device of every process, plus its shardings.

Params and optimizer state are replicated; batches are split along their leading (scene) axis.
The same code runs on 1 CPU, 8 fake CPU devices, one multi-GPU host or several hosts.
"""
from __future__ import annotations

import logging
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from decompgail_jax.errors import UserError

DATA_AXIS = "data"
_log = logging.getLogger(__name__)

# Cluster launchers that `jax.distributed.initialize()` detects by itself (only multi-task jobs count).
_CLUSTER_SIZE_VARS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")


def make_mesh(devices: Any = None) -> Mesh:
  """A 1-D mesh with axis `'data'` over `devices` (default: all devices of all processes)."""
  devices = jax.devices() if devices is None else list(devices)
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,),
                       devices=devices)


def replicated(mesh: Mesh) -> NamedSharding:
  """Sharding for params / optimizer state / scalars: a full copy on every device."""
  return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  """Sharding for batches: the leading axis split over `'data'`, the rest whole."""
  return NamedSharding(mesh, P(DATA_AXIS))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
  """Host-local batch (numpy pytree, leading axis = this process's scenes) -> global jax arrays.

  Each process passes its own slice (per-host data shards); the global leading size is
  `local size * process_count`.
  """
  sharding = batch_sharded(mesh)
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def per_device_batch(global_batch: int, grad_accum_steps: int, num_devices: int) -> int:
  """Scenes per device per micro step: global_batch / (grad_accum_steps * num_devices), exactly."""
  denom = grad_accum_steps * num_devices
  if global_batch <= 0 or grad_accum_steps <= 0 or global_batch % denom:
    raise UserError(f"config: train.global_batch={global_batch} is not a positive multiple of "
                    f"train.grad_accum_steps={grad_accum_steps} x {num_devices} devices")
  return global_batch // denom


def _env_int(name: str) -> int | None:
  value = os.environ.get(name)
  if value in (None, ""):
    return None
  try:
    return int(value)
  except ValueError:
    raise UserError(f"environment: {name}={value!r} is not an integer") from None


def multiprocess_requested() -> bool:
  """Whether the environment describes a multi-process job (JAX_* vars or a multi-task cluster job)."""
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    return True
  return any((_env_int(v) or 1) > 1 for v in _CLUSTER_SIZE_VARS)


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when the job is multi-process; logs process/device counts.

  Explicit variables win: JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES,
  JAX_PROCESS_ID. Otherwise a multi-task SLURM / Open MPI job is auto-detected by JAX. Must run
  before any other JAX call. Returns True when the distributed runtime was initialised.
  """
  initialized = False
  if multiprocess_requested():
    coordinator = os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    num_processes = _env_int("JAX_NUM_PROCESSES")
    process_id = _env_int("JAX_PROCESS_ID")
    if coordinator and (num_processes is None) != (process_id is None):
      raise UserError("environment: set both JAX_NUM_PROCESSES and JAX_PROCESS_ID (or neither)")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    initialized = True
  _log.info("process %d of %d; %d local devices, %d global devices (%s)", jax.process_index(),
            jax.process_count(), jax.local_device_count(), jax.device_count(), jax.devices()[0].platform)
  return initialized


def describe() -> str:
  """One line: process index / count and device counts."""
  return (f"process {jax.process_index()}/{jax.process_count()}, {jax.local_device_count()} local / "
          f"{jax.device_count()} global {jax.devices()[0].platform} devices")
