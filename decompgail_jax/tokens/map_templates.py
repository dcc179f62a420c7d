"""SMART's map-token templates (smart_catk.md fact 4), for `model.map_tokens = "templates"`.

A template is a polyline of 11 points in its own frame (point 0 at the origin, heading 0). A map
piece takes the template whose points 0, 5 and 10 are nearest its own 3 points (summed squared
distance) and the map encoder embeds that template's 22 numbers instead of the piece's 6.
Numpy only, so the CAT-K oracle tools can import it without jax.
"""
from __future__ import annotations

import os
import pickle

import numpy as np

from decompgail_jax.errors import UserError

TEMPLATE_POINTS = 11
SAMPLE_POINTS = (0, 5, 10)  # the template points a piece's 3 points are matched against (CAT-K's linspace(0, 10, 3))
TEMPLATE_DIM = 2 * TEMPLATE_POINTS


def arc_templates(num_lengths: int = 32, num_curvatures: int = 32, min_length: float = 1.0,
                  max_length: float = 5.5, max_curvature: float = 0.5) -> np.ndarray:
  """f32 [num_lengths * num_curvatures, 11, 2]: circular arcs on a grid of lengths x signed curvatures,
  11 points evenly spaced along each. Our own template set (deterministic, no data needed): the
  parity fixtures use it in place of CAT-K's file, which is derived from WOMD."""
  length = np.linspace(min_length, max_length, num_lengths)
  kappa = np.linspace(-max_curvature, max_curvature, num_curvatures)
  s = length[:, None, None] * np.linspace(0.0, 1.0, TEMPLATE_POINTS)[None, None, :]  # [L, 1, 11] arc length
  k = kappa[None, :, None]
  small = np.abs(k) < 1e-9
  safe = np.where(small, 1.0, k)
  x = np.where(small, s, np.sin(safe * s) / safe)
  y = np.where(small, 0.0 * s, (1.0 - np.cos(safe * s)) / safe)
  pts = np.stack(np.broadcast_arrays(x, y), -1)  # [L, K, 11, 2]
  return pts.reshape(-1, TEMPLATE_POINTS, 2).astype(np.float32)


def load_templates(path: str) -> np.ndarray:
  """f32 [N, 11, 2] from CAT-K's map token file (a pickle with "traj_src", e.g. map_traj_token5.pkl,
  read from the user's checkout) or an .npz with "map_templates". Pickles run code when loaded:
  read only files you trust. A missing file or a wrong shape is a one-line `UserError`."""
  if not os.path.isfile(path):
    raise UserError(f"{path}: map template file not found")
  try:
    if path.endswith(".npz"):
      with np.load(path, allow_pickle=False) as z:
        if "map_templates" not in z.files:
          raise UserError(f"{path}: field 'map_templates' missing")
        t = z["map_templates"]
    else:
      with open(path, "rb") as f:
        d = pickle.load(f)
      if not isinstance(d, dict) or "traj_src" not in d:
        raise UserError(f"{path}: field 'traj_src' missing (not a CAT-K map token file)")
      t = np.asarray(d["traj_src"])
  except UserError:
    raise
  except Exception as e:  # corrupt zip / pickle
    raise UserError(f"{path}: not a map template file ({type(e).__name__}: {e})") from None
  if t.ndim != 3 or t.shape[1:] != (TEMPLATE_POINTS, 2):
    raise UserError(f"{path}: map templates have shape {t.shape}, expected (N, {TEMPLATE_POINTS}, 2)")
  return t.astype(np.float32)
