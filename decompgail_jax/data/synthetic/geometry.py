"""Small 2-D polyline helpers shared by the road builders (numpy, no state)."""
from __future__ import annotations

import math

import numpy as np

SPACING = 1.0  # point spacing of lanes, lines and edges (m); WOMD uses ~0.5-1 m


def linspace(a: float, b: float, n: int) -> np.ndarray:
  """n evenly spaced values from a to b inclusive (np.linspace without its per-call overhead)."""
  if n == 1:
    return np.array([float(a)])
  u = np.arange(n) * ((b - a) / (n - 1)) + a
  u[-1] = b
  return u


def gradient(p: np.ndarray) -> np.ndarray:
  """Central differences along axis 0 (one-sided at the ends), as np.gradient with unit spacing."""
  g = np.empty(p.shape)
  g[1:-1] = (p[2:] - p[:-2]) / 2.0
  g[0] = p[1] - p[0]
  g[-1] = p[-1] - p[-2]
  return g


def unit(v) -> np.ndarray:
  v = np.asarray(v, np.float64)
  return v / max(float(np.hypot(v[0], v[1])), 1e-12)


def dir_of(theta: float) -> np.ndarray:
  return np.array([math.cos(theta), math.sin(theta)])


def rot90(v: np.ndarray) -> np.ndarray:
  """The left normal of a direction (x, y) -> (-y, x); works on [..., 2]."""
  return np.stack([-v[..., 1], v[..., 0]], -1)


def arc_length(pts: np.ndarray) -> np.ndarray:
  """float [n]: cumulative arc length of a polyline [n, 2]."""
  seg = np.hypot(*np.diff(pts, axis=0).T)
  return np.concatenate([[0.0], np.cumsum(seg)])


def resample(pts, spacing: float = SPACING) -> np.ndarray:
  """The polyline [n, 2] resampled at equal arc-length steps (<= spacing), end points kept."""
  pts = np.asarray(pts, np.float64)
  dxy = np.diff(pts, axis=0)
  seg = np.sqrt(dxy[:, 0] ** 2 + dxy[:, 1] ** 2)
  if (seg <= 1e-9).any():
    pts = pts[np.concatenate([[True], seg > 1e-9])]
    seg = seg[seg > 1e-9]
  cum = np.concatenate([[0.0], np.cumsum(seg)])
  n = max(2, int(math.ceil(cum[-1] / spacing - 1e-9)) + 1)
  s = linspace(0.0, cum[-1], n)
  return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], 1)


def bezier(p0, t0, p3, t3, k: float = 0.39, n: int = 96) -> np.ndarray:
  """Cubic Bezier [n, 2] from p0 (tangent t0) to p3 (tangent t3); control arms k * chord."""
  p0, p3 = np.asarray(p0, np.float64), np.asarray(p3, np.float64)
  chord = float(np.hypot(*(p3 - p0)))
  p1 = p0 + k * chord * unit(t0)
  p2 = p3 - k * chord * unit(t3)
  u = linspace(0.0, 1.0, n)[:, None]
  return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + u ** 3 * p3


def left_normals(pts: np.ndarray) -> np.ndarray:
  t = gradient(pts)
  t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12)[:, None]
  return rot90(t)


def offset(pts: np.ndarray, d: float) -> np.ndarray:
  """The polyline shifted by d along its left normal (d < 0: to the right)."""
  return pts + d * left_normals(pts)


def headings(pts: np.ndarray) -> np.ndarray:
  """float [n]: per-vertex heading (central differences), unwrapped along the polyline."""
  t = gradient(pts)
  a = np.arctan2(t[:, 1], t[:, 0])
  dd = np.diff(a)
  corr = np.where(np.abs(dd) < math.pi, 0.0, (dd + math.pi) % (2 * math.pi) - math.pi - dd)
  a[1:] += np.cumsum(corr)  # np.unwrap, lean
  return a


def straight(p0, p1, spacing: float = SPACING) -> np.ndarray:
  p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
  n = max(2, int(math.ceil(math.hypot(*(p1 - p0)) / spacing - 1e-9)) + 1)
  u = linspace(0.0, 1.0, n)[:, None]
  return p0 + u * (p1 - p0)


def arc_ref(length: float, radius: float, sign: float, n: int = 200) -> np.ndarray:
  """A circular-arc reference line of the given length, centred on the origin, heading +x at its middle."""
  ang = length / radius
  a = linspace(-ang / 2, ang / 2, n)
  x = radius * np.sin(a)
  y = sign * radius * (1 - np.cos(a))
  return np.stack([x, y - y.mean()], 1)


def s_curve_ref(length: float, amplitude: float, n: int = 200) -> np.ndarray:
  """A smooth S-shaped reference line (a sine of one period stretched over `length`)."""
  x = linspace(-length / 2, length / 2, n)
  y = amplitude * np.sin(np.pi * x / length)
  return np.stack([x, y], 1)


def rect(center, direction, along: float, across: float) -> np.ndarray:
  """A 4-point polygon [4, 2]: a rectangle `along` long (in `direction`) and `across` wide."""
  c = np.asarray(center, np.float64)
  u = unit(direction)
  n = rot90(u)
  a, b = 0.5 * along * u, 0.5 * across * n
  return np.stack([c - a - b, c + a - b, c + a + b, c - a + b])
