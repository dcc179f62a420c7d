"""One synthetic WOMD scenario from (seed, split, index), and whole datasets written as TFRecord shards.

Every scenario depends only on (seed, split, index) through its own `np.random.SeedSequence`, so
files are byte-identical for the same arguments whatever the number of worker processes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import multiprocessing
import os
import sys

import numpy as np

from decompgail_jax.data import tfrecord
from decompgail_jax.data.synthetic import behaviour, protos, roads
from decompgail_jax.data.synthetic import signals as sig
from decompgail_jax.errors import UserError

NUM_STEPS = 91
CURRENT_INDEX = 10
TEST_STEPS = 11
SPLITS = ("train", "val", "test")
_SPLIT_CODE = {"train": 0, "val": 1, "test": 2}


def scenario_rng(seed: int, split: str, index: int) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([int(seed), _SPLIT_CODE[split], int(index)]))


def scenario_id(seed: int, split: str, index: int) -> str:
  """16 hex characters derived from (seed, split, index), like WOMD's ids."""
  return hashlib.blake2b(f"synthetic-womd:{seed}:{split}:{index}".encode(), digest_size=8).hexdigest()


def shard_paths(output: str, split: str, shards: int) -> list[str]:
  return [os.path.join(output, f"{split}.tfrecord-{k:05d}-of-{shards:05d}") for k in range(shards)]


def _choose_sdc(tr: behaviour.Trajectories, rng) -> int | None:
  ok = (tr.kind == behaviour.KIND_DRIVER) & (tr.object_type == behaviour.TYPE_VEHICLE) & tr.valid.all(1)
  cand = np.nonzero(ok)[0]
  if len(cand) == 0:
    return None
  disp = np.hypot(tr.x[cand, -1] - tr.x[cand, 0], tr.y[cand, -1] - tr.y[cand, 0])
  r = np.hypot(tr.x[cand, CURRENT_INDEX], tr.y[cand, CURRENT_INDEX])
  score = np.minimum(disp, 40.0) - 0.3 * r + rng.uniform(0, 25, len(cand))
  return int(cand[np.argmax(score)])


def _occlude(valid: np.ndarray, keep: np.ndarray, rng) -> None:
  """Short occlusion gaps (2-5 steps) in a few tracks, never at the current step."""
  A, T = valid.shape
  for a in np.nonzero(~keep & (valid.sum(1) > 40))[0]:
    if rng.random() < 0.05:
      n = int(rng.integers(2, 6))
      t0 = int(rng.integers(CURRENT_INDEX + 2, T - n - 1))
      valid[a, t0:t0 + n] = False


def _select_predict(tr, valid, sdc, rng):
  fut = valid[:, CURRENT_INDEX + 1:].sum(1)
  moving = np.hypot(tr.x[:, -1] - tr.x[:, CURRENT_INDEX], tr.y[:, -1] - tr.y[:, CURRENT_INDEX]) > 2.0
  ok = (valid[:, CURRENT_INDEX] & (fut >= 50) & np.isin(tr.kind, [behaviour.KIND_DRIVER, behaviour.KIND_PED]))
  ok[sdc] = False
  cand = np.nonzero(ok)[0]
  if len(cand) == 0:
    return [], []
  score = moving[cand] * 2.0 + (tr.object_type[cand] != 1) * 0.8 + rng.random(len(cand))
  n = int(min(len(cand), rng.integers(2, 9)))
  pick = cand[np.argsort(-score)[:n]]
  diff = np.where(rng.random(n) < 0.7, 1, 2)
  ooi = []
  if len(pick) >= 2 and rng.random() < 0.6:
    d = np.hypot(tr.x[pick, CURRENT_INDEX, None] - tr.x[None, pick, CURRENT_INDEX],
                 tr.y[pick, CURRENT_INDEX, None] - tr.y[None, pick, CURRENT_INDEX])
    d[np.arange(len(pick)), np.arange(len(pick))] = np.inf
    i, j = np.unravel_index(np.argmin(d), d.shape)
    ooi = [int(pick[i]), int(pick[j])]
  return list(zip(pick.tolist(), diff.tolist())), ooi


def simulate_world(seed: int, index: int, split: str = "train", family: str | None = None):
  """(rng, network, signal plan or None, local-frame Trajectories, SDC index) of one scenario.

  `family` forces a road-network family (tests, pictures); by default it is drawn at random.
  """
  if split not in _SPLIT_CODE:
    raise UserError(f"--split: unknown split {split!r} (expected one of {', '.join(SPLITS)})")
  return _simulate(scenario_rng(seed, split, index), family, f"{split}/{index}")


def _simulate(rng: np.random.Generator, family: str | None, where: str):
  """(rng, network, plan, Trajectories, SDC index) of one world drawn from `rng` (see simulate_world)."""
  for _ in range(10):
    net = roads.build_network(rng, family)
    plan = sig.make_plan(net.lanes.group[net.controlled], net.lanes.arrow[net.controlled], rng) \
        if len(net.controlled) else None
    tr = behaviour.simulate(net, plan, rng, NUM_STEPS)
    sdc = _choose_sdc(tr, rng)
    if sdc is not None:
      return rng, net, plan, tr, sdc
  raise RuntimeError(f"scenario {where}: no vehicle valid at every step")  # pragma: no cover


def generate_scenario(seed: int, index: int, split: str = "train", family: str | None = None,
                      max_tracks: int = behaviour.MAX_TRACKS, tiles: int = 1) -> bytes:
  """Serialised `scenario_pb2.Scenario` bytes of one synthetic scenario (of a random family unless given).

  At most `max_tracks` tracks are kept (WOMD's 128 by default), those valid at the current step and
  nearest to the SDC first, as WOMD selects them; a smaller cap gives lighter scenes (the demo's).
  tiles > 1 lays that many independent worlds side by side on a grid (`_tile_worlds`): one world
  is one road family (~500-900 map pieces), a WOMD scene covers several (~2100 pieces, 50 sim
  agents), so tiles=4 gives scenes of WOMD's shape. tiles=1 (the default) is the single world.
  """
  if not 1 <= tiles <= len(_TILE_CELLS):
    raise UserError(f"--tiles: must be in [1, {len(_TILE_CELLS)}], got {tiles}")
  rng, net, plan, tr, sdc = simulate_world(seed, index, split, family)
  valid = tr.valid.copy()
  keep = np.zeros(len(valid), bool)
  keep[sdc] = True
  _occlude(valid, keep, rng)
  extra = _tile_worlds(seed, split, index, tiles, family, net)
  for t in extra:
    tr, valid = _concat_tracks(tr, valid, t)
  # Tracks seen at least once, at most max_tracks, nearest to the SDC first when there are too many.
  if not 1 <= max_tracks <= behaviour.MAX_TRACKS:
    raise UserError(f"--max-tracks: must be in [1, {behaviour.MAX_TRACKS}], got {max_tracks}")
  seen = np.nonzero(valid.any(1))[0]
  if len(seen) > max_tracks:
    d = np.hypot(tr.x[seen, CURRENT_INDEX] - tr.x[sdc, CURRENT_INDEX], tr.y[seen, CURRENT_INDEX] - tr.y[sdc, CURRENT_INDEX])
    d[~valid[seen, CURRENT_INDEX]] += 1e4
    seen = np.sort(seen[np.argsort(d)[:max_tracks]])
  order = seen[rng.permutation(len(seen))]
  sdc_new = int(np.nonzero(order == sdc)[0][0])

  # Global frame: random rotation, offset in the thousands of metres, a gently tilted ground plane.
  theta = rng.uniform(-np.pi, np.pi)
  off = rng.uniform(-8000.0, 8000.0, 2)
  z0, gx, gy = rng.uniform(-30.0, 250.0), rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01)
  cth, sth = math.cos(theta), math.sin(theta)

  def to_global(xy):
    return np.stack([cth * xy[..., 0] - sth * xy[..., 1] + off[0], sth * xy[..., 0] + cth * xy[..., 1] + off[1],
                     z0 + gx * xy[..., 0] + gy * xy[..., 1]], -1)

  v = valid[order]
  lx, ly = tr.x[order], tr.y[order]
  g = to_global(np.stack([lx, ly], -1))
  hd = (tr.heading[order] + theta + np.pi) % (2 * np.pi) - np.pi
  vx = cth * tr.vx[order] - sth * tr.vy[order]
  vy = sth * tr.vx[order] + cth * tr.vy[order]
  T = NUM_STEPS
  box = lambda a: np.repeat(a[order][:, None], T, 1)
  L, W, H = box(tr.length), box(tr.width), box(tr.height)
  z = g[..., 2] + H / 2
  zero = lambda a: np.where(v, a, 0.0)
  ids = rng.choice(np.arange(1, 5000), len(order), replace=False)
  arrays = protos.TrackArrays(ids=ids, object_type=tr.object_type[order], x=zero(g[..., 0]), y=zero(g[..., 1]),
                              z=zero(z), heading=zero(hd), vx=zero(vx), vy=zero(vy), length=zero(L), width=zero(W),
                              height=zero(H), valid=v)
  inv = np.empty(len(tr.kind), np.int64)
  inv[order] = np.arange(len(order))
  kept = np.zeros(len(tr.kind), bool)
  kept[order] = True
  sub = dict(x=tr.x, y=tr.y, kind=tr.kind, object_type=tr.object_type)
  ttp, ooi = _select_predict(_Sub(**sub), valid & kept[:, None], sdc, rng)
  ttp = [(int(inv[a]), d) for a, d in ttp]
  ooi = [int(ids[inv[a]]) for a in ooi]

  feats, states, stop_xyz, sig_ids = _map_and_signals(net, plan, to_global, rng)
  for k, t in enumerate(extra, 1):
    shifted = lambda xy, d=t.shift: to_global(xy + d)
    f, st, sx, si = _map_and_signals(t.net, t.plan, shifted, t.rng, id_offset=k * _TILE_ID_STRIDE)
    feats, states = feats + f, np.concatenate([states, st], 1)
    stop_xyz, sig_ids = np.concatenate([stop_xyz, sx]), np.concatenate([sig_ids, si])

  num_steps = NUM_STEPS
  if split == "test":
    num_steps = TEST_STEPS
    arrays = protos.TrackArrays(**{k: (a[:, :TEST_STEPS] if a.ndim == 2 else a)
                                   for k, a in vars(arrays).items()})
    seen_t = arrays.valid.any(1)
    remap = -np.ones(len(seen_t), np.int64)
    remap[seen_t] = np.arange(int(seen_t.sum()))
    arrays = protos.TrackArrays(**{k: a[seen_t] for k, a in vars(arrays).items()})
    sdc_new = int(remap[sdc_new])
    ttp = [(int(remap[a]), d) for a, d in ttp if remap[a] >= 0]
    states = states[:TEST_STEPS]
  return protos.build_scenario(
      scenario_id=scenario_id(seed, split, index), num_steps=num_steps, current_time_index=CURRENT_INDEX,
      sdc_track_index=sdc_new, tracks=arrays, tracks_to_predict=ttp, objects_of_interest=ooi,
      map_features=feats, signal_lane_ids=sig_ids, signal_states=states, signal_stop_xyz=stop_xyz)


class _Sub:
  def __init__(self, **kw):
    self.__dict__.update(kw)


def _map_and_signals(net: roads.Network, plan, to_global, rng, id_offset: int = 0):
  """(map features, signal states i32 [T, S], stop points f64 [S, 3], signal lane ids i64 [S]) of one
  world; `id_offset` is added to every feature id (and id reference) so tiled worlds never collide."""
  feats, lane_fid = _map_features(net, to_global, rng)
  if id_offset:
    feats = [_offset_ids(f, id_offset) for f in feats]
    lane_fid = lane_fid + id_offset
  ctrl = net.controlled
  if plan is None or not len(ctrl):
    return feats, np.zeros((NUM_STEPS, 0), np.int32), np.zeros((0, 3)), np.zeros(0, np.int64)
  states = sig.lane_states(plan, np.arange(NUM_STEPS) * 0.1)
  stop_xyz = to_global(np.stack([net.lanes.pts[net.lanes.start[l]] for l in ctrl]))
  return feats, states, stop_xyz, lane_fid[ctrl]


def _offset_ids(f: dict, d: int) -> dict:
  """A map-feature dict with `d` added to its id and to the ids it refers to."""
  g = dict(f, id=int(f["id"]) + d)
  for key in ("entry", "exit", "lanes"):
    if key in g:
      g[key] = [int(i) + d for i in g[key]]
  for key in ("left", "right"):
    if key in g:
      g[key] = [(int(n[0]) + d,) + tuple(n[1:]) for n in g[key]]
  return g


# Tiled worlds: grid cells (column, row) of tiles 1, 2, ... around world 0 at (0, 0); feature ids of
# tile k are shifted by k * _TILE_ID_STRIDE (one world has < 1000 features; ids stay int32).
_TILE_CELLS = ((0, 0), (1, 0), (0, 1), (1, 1), (-1, 0), (-1, 1), (0, -1), (1, -1), (-1, -1))
_TILE_ID_STRIDE = 100_000
_TILE_GAP_M = 20.0  # between the lane extents of neighbouring tiles (edges and sidewalks lie in it)


@dataclasses.dataclass(frozen=True)
class _Tile:
  """One extra world of a tiled scenario: its network, plan, occluded trajectories (local frame of
  that world), validity, rng (for its map-feature ids) and shift f64 [2] into world 0's frame."""
  net: roads.Network
  plan: object
  tr: behaviour.Trajectories
  valid: np.ndarray
  rng: np.random.Generator
  shift: np.ndarray


def _tile_worlds(seed: int, split: str, index: int, tiles: int, family: str | None, net0: roads.Network) -> list:
  """Worlds 1 .. tiles-1 of a tiled scenario, each from its own SeedSequence (world 0's stream is
  untouched), centred in grid cells of one size (the largest extent plus a gap), so none overlap."""
  out = []
  for k in range(1, tiles):
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SPLIT_CODE[split], int(index), k]))
    _, net, plan, tr, sdc = _simulate(rng, family, f"{split}/{index} tile {k}")
    valid = tr.valid.copy()
    keep = np.zeros(len(valid), bool)
    _occlude(valid, keep, rng)
    out.append((net, plan, tr, valid, rng))
  if not out:
    return []
  ext = np.stack([net0.extent] + [o[0].extent for o in out])  # [tiles, 4]
  cell = (ext[:, 2:] - ext[:, :2]).max(0) + _TILE_GAP_M
  centre = (ext[:, :2] + ext[:, 2:]) / 2
  return [_Tile(net, plan, tr, valid, rng, centre[0] - centre[k] + cell * np.asarray(_TILE_CELLS[k], float))
          for k, (net, plan, tr, valid, rng) in enumerate(out, 1)]


def _concat_tracks(tr: behaviour.Trajectories, valid: np.ndarray, t: _Tile):
  """World 0's trajectories (and validity) followed by tile t's, moved into world 0's frame."""
  o = t.tr
  moved = dataclasses.replace(o, x=np.where(t.valid, o.x + t.shift[0], 0.0), y=np.where(t.valid, o.y + t.shift[1], 0.0))
  cat = {f.name: np.concatenate([getattr(tr, f.name), getattr(moved, f.name)]) for f in dataclasses.fields(tr)}
  return behaviour.Trajectories(**cat), np.concatenate([valid, t.valid])


def _map_features(net: roads.Network, to_global, rng):
  """Map features with unique ids (lanes first), in the global frame."""
  L = net.lanes
  base = int(rng.integers(1, 400))
  lane_fid = base + np.arange(L.num_lanes, dtype=np.int64)
  feats = []
  entries = [[] for _ in range(L.num_lanes)]
  for a in range(L.num_lanes):
    for b in L.exits[a]:
      if b >= 0:
        entries[b].append(a)
  for l in range(L.num_lanes):
    n = int(L.count[l])
    nbs = []
    for tab in (L.left_nb, L.right_nb):
      o = int(tab[l])
      nbs.append([(int(lane_fid[o]), 0, n - 1, 0, int(L.count[o]) - 1)] if o >= 0 else [])
    feats.append(dict(id=lane_fid[l], kind="lane", type=int(L.lane_type[l]), speed_limit_mph=float(L.speed_mph[l]),
                      xyz=to_global(L.points(l)), entry=[int(lane_fid[e]) for e in entries[l]],
                      exit=[int(lane_fid[e]) for e in L.exits[l] if e >= 0], left=nbs[0], right=nbs[1],
                      interpolating=bool(L.junction[l])))
  nid = base + L.num_lanes
  for kind, items in (("road_line", net.lines), ("road_edge", net.edges)):
    for pts, typ in items:
      feats.append(dict(id=nid, kind=kind, type=int(typ), xyz=to_global(pts)))
      nid += 1
  for pos, lanes in net.stop_signs:
    feats.append(dict(id=nid, kind="stop_sign", xyz=to_global(np.asarray(pos)[None]), lanes=lane_fid[lanes].tolist()))
    nid += 1
  for kind, items in (("crosswalk", net.crosswalks), ("speed_bump", net.speed_bumps), ("driveway", net.driveways)):
    for poly in items:
      feats.append(dict(id=nid, kind=kind, xyz=to_global(poly)))
      nid += 1
  return feats, lane_fid


# ---------------------------------------------------------------------------------------------------
# Datasets.

def _work(task):
  seed, split, start, stop, max_tracks, tiles = task
  return [generate_scenario(seed, i, split, max_tracks=max_tracks, tiles=tiles) for i in range(start, stop)]


def write_dataset(output: str, num_scenarios: int, seed: int, shards: int = 1, split: str = "train",
                  workers: int = 1, progress: bool = True, chunk: int = 4,
                  max_tracks: int = behaviour.MAX_TRACKS, tiles: int = 1) -> list[str]:
  """Writes `num_scenarios` scenarios as `output/<split>.tfrecord-0000k-of-0000K`; returns the paths.

  Shard k holds the contiguous indices [k*N//K, (k+1)*N//K). Workers generate chunks in parallel;
  shards are written atomically, in order, as soon as all their chunks are in. `tiles`: see
  `generate_scenario` (4 gives WOMD-shaped scenes).
  """
  if split not in _SPLIT_CODE:
    raise UserError(f"--split: unknown split {split!r} (expected one of {', '.join(SPLITS)})")
  if num_scenarios < 1:
    raise UserError(f"--num-scenarios: must be >= 1, got {num_scenarios}")
  if shards < 1 or shards > num_scenarios:
    raise UserError(f"--shards: must be in [1, {num_scenarios}], got {shards}")
  if workers < 1:
    raise UserError(f"--workers: must be >= 1, got {workers}")
  if os.path.exists(output) and not os.path.isdir(output):
    raise UserError(f"{output}: --output exists and is not a directory")
  os.makedirs(output, exist_ok=True)
  paths = shard_paths(output, split, shards)
  bounds = [(k * num_scenarios // shards, (k + 1) * num_scenarios // shards) for k in range(shards)]
  tasks, owner = [], []
  for k, (a, b) in enumerate(bounds):
    for c in range(a, b, chunk):
      tasks.append((seed, split, c, min(c + chunk, b), int(max_tracks), int(tiles)))
      owner.append(k)
  from tqdm import tqdm

  bar = tqdm(total=num_scenarios, desc=f"synthetic {split}", unit="scn", file=sys.stderr, disable=not progress)
  pending: list[bytes] = []
  shard = 0
  pool = None
  try:
    if workers > 1:
      pool = multiprocessing.get_context("spawn").Pool(workers)
      results = pool.imap(_work, tasks)
    else:
      results = map(_work, tasks)
    for k, recs in zip(owner, results):
      pending += recs
      bar.update(len(recs))
      # Chunks arrive in order, so a shard is complete when its count is reached.
      if len(pending) == bounds[shard][1] - bounds[shard][0]:
        tfrecord.write_tfrecord(paths[shard], pending)
        pending = []
        shard += 1
  finally:
    if pool is not None:
      pool.close()
      pool.join()
    bar.close()
  return paths


def ensure_datasets(cfg, progress: bool = True) -> dict:
  """Generates every split of a `configs/synthetic.py` config whose shards are not all there yet.

  Returns {split: [shard paths]}. Used by bin/demo to create data/synthetic/ on first run.
  """
  out = {}
  for split, sc in cfg.splits.items():
    paths = shard_paths(cfg.output, split, int(sc.shards))
    if not all(os.path.isfile(p) for p in paths):
      paths = write_dataset(cfg.output, int(sc.num_scenarios), int(cfg.seed), shards=int(sc.shards), split=split,
                            workers=int(cfg.workers), progress=progress,
                            max_tracks=int(cfg.get("max_tracks", behaviour.MAX_TRACKS)))
    out[split] = paths
  return out
