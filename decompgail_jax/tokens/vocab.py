"""The motion-token vocabulary: k-disks clustering of 0.5 s snippets, and its versioned `.npz` file.

A token is 6 poses (x, y, heading) at 10 Hz in the frame of pose 0 (pose 0 is (0, 0, 0)); the
boxes of a token are the canonical per-type box drawn at those poses (smart_catk.md 5.1, 5.5).
Token 0 of every type is "stand still". Everything here is numpy (offline, not on a jit path).
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile

import ml_collections
import numpy as np

from decompgail_jax.errors import UserError
from decompgail_jax.tokens import config as tokcfg

VOCAB_FORMAT_VERSION = 1
NUM_TYPES = 3
POSES_PER_TOKEN = 6  # pose 0 (the start) plus 5 sub-steps at 10 Hz


def wrap_angle(a):
  """Wraps radians to [-pi, pi)."""
  return (a + np.pi) % (2 * np.pi) - np.pi


def box_corners_np(x, y, theta, length: float, width: float) -> np.ndarray:
  """Corners [..., 4, 2] in the fixed order front-left, front-right, rear-right, rear-left."""
  c, s = np.cos(theta), np.sin(theta)
  lx = np.array([0.5, 0.5, -0.5, -0.5], np.float32) * length
  ly = np.array([0.5, -0.5, -0.5, 0.5], np.float32) * width
  cx = x[..., None] + c[..., None] * lx - s[..., None] * ly
  cy = y[..., None] + s[..., None] * lx + c[..., None] * ly
  return np.stack([cx, cy], -1).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Vocab:
  """A motion vocabulary for the 3 agent types (numpy side).

  traj: f32 [3, V, 6, 3]   (x, y, heading) of the 6 poses of each token, frame of pose 0.
  box_size: f32 [3, 2]     canonical (length, width) per type.
  tolerance: f32 [3]       k-disks tolerance used per type (metres).
  counts: i32 [3, V]       snippets in each token's disk (0 for filler tokens).
  version: int             file-format version.
  map_templates: f32 [N, 11, 2] or None: SMART's map-token templates (a vocabulary imported from
    CAT-K carries them; `tokens.map_templates`).
  """
  traj: np.ndarray
  box_size: np.ndarray
  tolerance: np.ndarray
  counts: np.ndarray
  version: int = VOCAB_FORMAT_VERSION
  map_templates: np.ndarray | None = None

  @property
  def size(self) -> int:
    return int(self.traj.shape[1])

  @property
  def boxes(self) -> np.ndarray:
    """f32 [3, V, 6, 4, 2]: the canonical box at every pose of every token."""
    t = self.traj
    return np.stack([box_corners_np(t[k, ..., 0], t[k, ..., 1], t[k, ..., 2], *self.box_size[k])
                     for k in range(NUM_TYPES)])

  @property
  def content_hash(self) -> str:
    """16 hex digits of sha256 over the format version, the poses, the box sizes and any map templates."""
    h = hashlib.sha256()
    h.update(np.int64(self.version).tobytes())
    h.update(np.ascontiguousarray(self.traj, np.float32).tobytes())
    h.update(np.ascontiguousarray(self.box_size, np.float32).tobytes())
    if self.map_templates is not None:  # absent: the hash of a vocabulary without templates is unchanged
      h.update(np.ascontiguousarray(self.map_templates, np.float32).tobytes())
    return h.hexdigest()[:16]


def save_vocab(vocab: Vocab, path: str) -> None:
  """Writes the vocabulary atomically (temp name + os.replace) as a small `.npz`."""
  d = os.path.dirname(os.path.abspath(path))
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=".vocab-", suffix=".npz", dir=d)
  os.close(fd)
  try:
    extra = {} if vocab.map_templates is None else {"map_templates": vocab.map_templates.astype(np.float32)}
    np.savez(tmp, version=np.int64(vocab.version), traj=vocab.traj.astype(np.float32),
             box_size=vocab.box_size.astype(np.float32), tolerance=vocab.tolerance.astype(np.float32),
             counts=vocab.counts.astype(np.int32), content_hash=np.str_(vocab.content_hash),
             type_names=np.array(tokcfg.TYPE_NAMES), **extra)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def load_vocab(path: str) -> Vocab:
  """Reads a vocabulary `.npz` (`package:<file>` names a packaged one); a wrong version, shape or hash
  is a one-line `UserError`."""
  from decompgail_jax.pretrained import resolve_file
  path = resolve_file(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: vocabulary file not found")
  try:
    with np.load(path, allow_pickle=False) as z:
      d = {k: z[k] for k in z.files}
  except Exception as e:  # corrupt zip / npy
    raise UserError(f"{path}: not a vocabulary .npz ({type(e).__name__}: {e})") from None
  for k in ("version", "traj", "box_size", "tolerance", "counts", "content_hash"):
    if k not in d:
      raise UserError(f"{path}: vocabulary field {k!r} missing")
  if int(d["version"]) != VOCAB_FORMAT_VERSION:
    raise UserError(f"{path}: vocabulary field 'version' is {int(d['version'])}, expected {VOCAB_FORMAT_VERSION}")
  traj = d["traj"]
  if traj.ndim != 4 or traj.shape[0] != NUM_TYPES or traj.shape[2:] != (POSES_PER_TOKEN, 3):
    raise UserError(f"{path}: vocabulary field 'traj' has shape {traj.shape}, expected (3, V, 6, 3)")
  templates = d.get("map_templates")
  if templates is not None and (templates.ndim != 3 or templates.shape[1:] != (11, 2)):
    raise UserError(f"{path}: vocabulary field 'map_templates' has shape {templates.shape}, expected (N, 11, 2)")
  v = Vocab(traj=traj.astype(np.float32), box_size=d["box_size"].astype(np.float32),
            tolerance=d["tolerance"].astype(np.float32), counts=d["counts"].astype(np.int32),
            version=int(d["version"]), map_templates=None if templates is None else templates.astype(np.float32))
  if v.content_hash != str(d["content_hash"]):
    raise UserError(f"{path}: vocabulary field 'content_hash' {str(d['content_hash'])} does not match the content "
                    f"({v.content_hash})")
  return v


# ------------------------------------------------------------------------------------------------
# Snippet collection.

def clean_heading_np(heading: np.ndarray, valid: np.ndarray, threshold: float) -> np.ndarray:
  """Copies a heading forward over jumps > threshold between consecutive valid steps (P9).

  heading, valid: [A, T]. Sequential in t (flips propagate), vectorised over agents.
  """
  h = heading.astype(np.float32).copy()
  for t in range(h.shape[1] - 1):
    both = valid[:, t] & valid[:, t + 1]
    jump = np.abs(wrap_angle(h[:, t] - h[:, t + 1])) > threshold
    sel = both & jump
    h[sel, t + 1] = h[sel, t]
  return h


def collect_segments(xy: np.ndarray, heading: np.ndarray, valid: np.ndarray, agent_type: np.ndarray,
                     cfg: ml_collections.ConfigDict) -> list[np.ndarray]:
  """0.5 s snippets of logged motion, per type: a list of 3 arrays f32 [n_k, 6, 3].

  xy [A, T, 2], heading [A, T], valid [A, T] (padding agents all False), agent_type [A].
  Snippets start at t = 0, 5, ..., and need all 6 steps valid; agents with fewer than
  `cfg.min_valid_steps` valid steps are skipped. Poses are in the frame of the snippet's pose 0.
  """
  shift = int(cfg.shift)
  h = clean_heading_np(heading, valid, float(cfg.heading_threshold))
  keep = valid.sum(1) >= int(cfg.min_valid_steps)
  T = xy.shape[1]
  out = [[] for _ in range(NUM_TYPES)]
  for t in range(0, T - shift, shift):
    ok = keep & valid[:, t:t + shift + 1].all(1)
    if not ok.any():
      continue
    p = xy[ok, t:t + shift + 1].astype(np.float64)
    th = h[ok, t:t + shift + 1].astype(np.float64)
    d = p - p[:, :1]
    c, s = np.cos(th[:, :1]), np.sin(th[:, :1])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    seg = np.stack([lx, ly, wrap_angle(th - th[:, :1])], -1).astype(np.float32)
    types = agent_type[ok]
    for k in range(NUM_TYPES):
      out[k].append(seg[types == k])
  return [np.concatenate(o) if o else np.zeros((0, POSES_PER_TOKEN, 3), np.float32) for o in out]


def kinematic_segments(rng: np.random.Generator, n: int, agent_type: int) -> np.ndarray:
  """Plausible unicycle snippets f32 [n, 6, 3] for a type (tests, and filler when data are scarce)."""
  vmax, amax, wstd = [(30.0, 4.0, 0.15), (2.5, 1.0, 0.6), (10.0, 2.0, 0.3)][agent_type]
  v0 = rng.uniform(0.0, vmax, n) * (rng.uniform(size=n) > 0.1)
  if agent_type == 0:
    rev = rng.uniform(size=n) < 0.03
    v0 = np.where(rev, -rng.uniform(0.0, 3.0, n), v0)
  acc = rng.uniform(-amax, amax, n)
  w = rng.normal(0.0, wstd, n) * np.minimum(1.0, 8.0 / np.maximum(np.abs(v0), 1e-3))
  sub = 10
  dt = 0.1 / sub
  x = np.zeros(n)
  y = np.zeros(n)
  th = np.zeros(n)
  v = v0.copy()
  poses = [np.zeros((n, 3))]
  for i in range(5 * sub):
    vn = np.where(v0 >= 0, np.maximum(v + acc * dt, 0.0), np.minimum(v + acc * dt, 0.0))
    vm = 0.5 * (v + vn)
    thm = th + 0.5 * w * dt
    x = x + vm * np.cos(thm) * dt
    y = y + vm * np.sin(thm) * dt
    th = th + w * dt
    v = vn
    if (i + 1) % sub == 0:
      poses.append(np.stack([x, y, wrap_angle(th)], -1))
  return np.stack(poses, 1).astype(np.float32)


def dedup_segments(seg: np.ndarray, resolution: float) -> np.ndarray:
  """Drops snippets equal to an earlier one after rounding to `resolution` (approximate dedup)."""
  if len(seg) == 0:
    return seg
  key = np.round(seg.reshape(len(seg), -1) / resolution).astype(np.int64)
  _, first = np.unique(key, axis=0, return_index=True)
  return seg[np.sort(first)]


# ------------------------------------------------------------------------------------------------
# k-disks.

def _final_box(seg: np.ndarray, size) -> np.ndarray:
  """f32 [n, 4, 2]: the canonical box at each snippet's final pose."""
  return box_corners_np(seg[:, -1, 0], seg[:, -1, 1], seg[:, -1, 2], *size)


def _mean_corner_dist(boxes: np.ndarray, box: np.ndarray) -> np.ndarray:
  """[n]: mean over the 4 corners of the Euclidean distance between boxes [n,4,2] and box [4,2]."""
  return np.sqrt(((boxes - box) ** 2).sum(-1)).mean(-1)


def kdisks(seg: np.ndarray, size, num_tokens: int, tol: float, rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
  """k-disks over snippets [n, 6, 3] whose row 0 is the all-zero stand-still snippet.

  Iteration 0 centres on snippet 0; later centres are uniform over the remaining pool. The disk is
  every remaining snippet whose final canonical box is within `tol` (mean corner distance) of the
  centre's; the token is the mean of the disk's 6-pose trajectories (heading averaged, wrapped).
  Returns (tokens f32 [k, 6, 3], counts i32 [k]) with k <= num_tokens (fewer if the pool runs out).
  """
  boxes = _final_box(seg, size)
  alive = np.ones(len(seg), bool)
  idx = np.arange(len(seg))
  tokens, counts = [], []
  for i in range(num_tokens):
    n_alive = int(alive.sum())
    if n_alive == 0:
      break
    if n_alive < 0.7 * len(idx):  # compact now and then, so each pass is over live snippets mostly
      idx, boxes, seg, alive = idx[alive], boxes[alive], seg[alive], alive[alive]
    live = np.flatnonzero(alive)
    c = live[0] if i == 0 else live[rng.integers(len(live))]
    member = alive & (_mean_corner_dist(boxes, boxes[c]) <= tol)
    member[c] = True
    m = seg[member].astype(np.float64)
    tok = m.mean(0)
    tok[:, 2] = wrap_angle(tok[:, 2])
    tok[0] = 0.0
    tokens.append(tok.astype(np.float32))
    counts.append(int(member.sum()))
    alive &= ~member
  return np.stack(tokens), np.asarray(counts, np.int32)


def fill_tokens(tokens: np.ndarray, size, num_tokens: int, tol: float, agent_type: int,
                rng: np.random.Generator) -> np.ndarray:
  """Tops a short vocabulary up to `num_tokens` with kinematic snippets more than `tol` from all others."""
  boxes = _final_box(tokens, size).reshape(len(tokens), 8)
  out = [tokens]
  have = len(tokens)
  tries = 0
  while have < num_tokens:
    tries += 1
    if tries > 200:
      raise UserError(f"vocabulary: cannot fill {num_tokens} tokens for type {agent_type} at tolerance {tol}")
    cand = kinematic_segments(rng, 4096, agent_type)
    cb = _final_box(cand, size)
    mind = np.full(len(cand), np.inf)
    for s in range(0, len(boxes), 512):
      ref = boxes[s:s + 512].reshape(-1, 1, 4, 2)
      mind = np.minimum(mind, np.sqrt(((cb[None] - ref) ** 2).sum(-1)).mean(-1).min(0))
    for j in rng.permutation(len(cand)):
      if have >= num_tokens:
        break
      if mind[j] > tol:
        out.append(cand[j:j + 1])
        have += 1
        mind = np.minimum(mind, np.sqrt(((cb - cb[j]) ** 2).sum(-1)).mean(-1))
    boxes = _final_box(np.concatenate(out), size).reshape(-1, 8)
  return np.concatenate(out)[:num_tokens]


def build_vocab(segments: list[np.ndarray], cfg: ml_collections.ConfigDict) -> Vocab:
  """k-disks per type over collected snippets (one array [n_k, 6, 3] per type), seeded by cfg.seed.

  Per type: dedup, random cap to cfg.max_segments, prepend the stand-still snippet, k-disks with
  the type's tolerance and canonical box; if the pool runs out first, the rest of the vocabulary is
  filled with kinematic snippets further than the tolerance from every token (counts 0).
  """
  rng = np.random.default_rng(int(cfg.seed))
  sizes = tokcfg.box_sizes(cfg)
  tols = tokcfg.tolerances(cfg)
  V = int(cfg.vocab_size)
  trajs, counts = [], []
  for k in range(NUM_TYPES):
    seg = dedup_segments(np.asarray(segments[k], np.float32), float(cfg.dedup_resolution))
    if len(seg) > int(cfg.max_segments):
      seg = seg[np.sort(rng.choice(len(seg), int(cfg.max_segments), replace=False))]
    pool = np.concatenate([np.zeros((1, POSES_PER_TOKEN, 3), np.float32), seg])
    tok, cnt = kdisks(pool, sizes[k], V, tols[k], rng)
    if len(tok) < V:
      tok = fill_tokens(tok, sizes[k], V, tols[k], k, rng)
      cnt = np.concatenate([cnt, np.zeros(V - len(cnt), np.int32)])
    trajs.append(tok)
    counts.append(cnt)
  return Vocab(traj=np.stack(trajs).astype(np.float32), box_size=np.asarray(sizes, np.float32),
               tolerance=np.asarray(tols, np.float32), counts=np.stack(counts).astype(np.int32))


def synthetic_vocab(cfg: ml_collections.ConfigDict, segments_per_type: int = 20000) -> Vocab:
  """A vocabulary clustered from kinematic snippets (no data needed): for tests and smoke runs."""
  rng = np.random.default_rng(int(cfg.seed) + 1000)
  segs = [kinematic_segments(rng, segments_per_type, k) for k in range(NUM_TYPES)]
  return build_vocab(segs, cfg)


# ------------------------------------------------------------------------------------------------
# CAT-K token files.

def vocab_from_catk_boxes(token_all: dict, map_templates: np.ndarray | None = None) -> Vocab:
  """A `Vocab` from CAT-K's agent token file content {"veh" | "ped" | "cyc": [V, 6, 4, 2]}: each token's
  6 canonical boxes (corners front-left, front-right, rear-right, rear-left) in the frame of its start
  pose. Poses are the box centres with the heading of rear-left -> front-left; the box size per type is
  the mean side length. Tolerances and counts are unknown there (0)."""
  trajs, sizes = [], []
  for name in tokcfg.TYPE_NAMES:
    if name not in token_all:
      raise UserError(f"CAT-K agent token file: field {name!r} missing")
    b = np.asarray(token_all[name], np.float64)
    if b.ndim != 4 or b.shape[1:] != (POSES_PER_TOKEN, 4, 2):
      raise UserError(f"CAT-K agent token file: field {name!r} has shape {b.shape}, expected (V, 6, 4, 2)")
    centre = b.mean(2)
    front = b[:, :, 0] - b[:, :, 3]
    heading = np.arctan2(front[..., 1], front[..., 0])
    trajs.append(np.concatenate([centre, heading[..., None]], -1))
    sizes.append([np.linalg.norm(front, axis=-1).mean(), np.linalg.norm(b[:, :, 0] - b[:, :, 1], axis=-1).mean()])
  if len({t.shape[0] for t in trajs}) != 1:
    raise UserError(f"CAT-K agent token file: vocabulary sizes differ by type {[t.shape[0] for t in trajs]}")
  V = trajs[0].shape[0]
  return Vocab(traj=np.stack(trajs).astype(np.float32), box_size=np.asarray(sizes, np.float32),
               tolerance=np.zeros(NUM_TYPES, np.float32), counts=np.zeros((NUM_TYPES, V), np.int32),
               map_templates=None if map_templates is None else np.asarray(map_templates, np.float32))
