"""Kinematic features (trajectory_features.py): central differences with NaN padding, in float32.

Shapes: leading dims `...`, T steps on the last axis. Divisions are by float32(0.1) and
float32(0.1 ** 2) as the official code divides by the Python floats (wosac.md 3.1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DT = 0.1
_PI = np.float32(np.pi)
_TWO_PI = np.float32(2 * np.pi)


def central_diff(v: jax.Array) -> jax.Array:
  """[..., T] -> [..., T]: (v[t+1] - v[t-1]) / 2, NaN at t=0 and t=T-1."""
  pad = jnp.full(v.shape[:-1] + (1,), jnp.nan, v.dtype)
  return jnp.concatenate([pad, (v[..., 2:] - v[..., :-2]) / np.float32(2.0), pad], axis=-1)


def central_and(valid: jax.Array) -> jax.Array:
  """bool [..., T] -> [..., T]: valid[t-1] & valid[t+1], False at both ends."""
  pad = jnp.zeros(valid.shape[:-1] + (1,), bool)
  return jnp.concatenate([pad, valid[..., 2:] & valid[..., :-2], pad], axis=-1)


def wrap_angle(a: jax.Array) -> jax.Array:
  """((a + pi) mod 2 pi) - pi with floor-mod and float32 pi."""
  return jnp.mod(a + _PI, _TWO_PI) - _PI


def linear_speed(x: jax.Array, y: jax.Array, z: jax.Array, dt: float = DT) -> jax.Array:
  """f32 [..., T]: |central diff of (x, y, z)| / dt (3D; pass z = 0 for the 2D TTC speed)."""
  dx, dy, dz = central_diff(x), central_diff(y), central_diff(z)
  return jnp.sqrt(dx * dx + dy * dy + dz * dz) / np.float32(dt)


def kinematic_features(x: jax.Array, y: jax.Array, z: jax.Array, heading: jax.Array,
                       dt: float = DT) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """(linear_speed, linear_acceleration, angular_speed, angular_acceleration), each f32 [..., T]."""
  speed = linear_speed(x, y, z, dt)
  accel = central_diff(speed) / np.float32(dt)
  dh_step = wrap_angle(central_diff(heading) * np.float32(2.0)) / np.float32(2.0)
  dh = dh_step / np.float32(dt)
  d2h_step = wrap_angle(central_diff(dh_step) * np.float32(2.0)) / np.float32(2.0)
  d2h = d2h_step / np.float32(dt ** 2)
  return speed, accel, dh, d2h


def kinematic_validity(valid: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(speed_valid, accel_valid) from a bool [..., T] validity: central-and once and twice."""
  speed_valid = central_and(valid)
  return speed_valid, central_and(speed_valid)
