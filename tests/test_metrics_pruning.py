"""The exact pruned searches equal brute force: nearest object (dense, overlapping boxes), grouped
road-edge search, and the traffic-light search restricted to the steps that cross a stop line.

The searches pick the same segment / object as brute force; values can differ from a differently
fused brute-force program only by float32 rounding (a few ulp of the coordinates), never by a
different choice, which would show as a gap of centimetres at least.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.metrics import interaction, map_features as mf


def _close(got, want, origin):
  """Equal up to float32 rounding at the coordinates' scale (8 ulp)."""
  tol = 8 * float(np.spacing(np.float32(abs(origin[0]) + abs(origin[1]) + 64.0)))
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=tol)


def _dense_objects(rng, A, T, spread, origin):
  """A boxes in a `spread`-metre square (cars and pedestrians, many overlapping), random validity."""
  ped = rng.random(A) < 0.3
  length = np.where(ped, rng.uniform(0.4, 1.0, A), rng.uniform(3.5, 6.0, A)).astype(np.float32)
  width = np.where(ped, rng.uniform(0.4, 1.0, A), rng.uniform(1.6, 2.4, A)).astype(np.float32)
  f = lambda v: jnp.asarray(np.asarray(v, np.float32))
  return dict(x=f(origin[0] + rng.uniform(0, spread, (A, T))), y=f(origin[1] + rng.uniform(0, spread, (A, T))),
              heading=f(rng.uniform(-np.pi, np.pi, (A, T))), length=f(np.repeat(length[:, None], T, 1)),
              width=f(np.repeat(width[:, None], T, 1)), valid=jnp.asarray(rng.random((A, T)) < 0.85))


@pytest.mark.parametrize("spread,origin,candidates", [
    (8.0, (0.0, 0.0), 2),           # ~40 boxes in 8 x 8 m: most pairs overlap, many rounds.
    (15.0, (4200.0, -7300.0), 4),   # WOMD-like coordinates (float32 rounding of the corners).
    (60.0, (-12000.0, 9000.0), 8),
    (30.0, (0.0, 0.0), 64),         # more candidates than objects: plain brute force.
])
def test_pruned_nearest_object_equals_brute_force(spread, origin, candidates):
  rng = np.random.default_rng(int(spread))
  A, K, T = 40, 6, 7
  other = _dense_objects(rng, A, T, spread, origin)
  # Ego rows are the first K objects (as in the metrics' order); some steps invalid.
  ego = {k: v[:K] for k, v in other.items()}
  self_mask = jnp.eye(K, A, dtype=bool)
  brute = jax.jit(interaction.distance_to_nearest_object)(ego, other, self_mask)
  pruned = jax.jit(lambda e, o, m: interaction.distance_to_nearest_object(e, o, m, candidates=candidates))(
      ego, other, self_mask)
  _close(pruned, brute, origin)
  assert np.any(np.asarray(brute) < 0) and np.any(np.asarray(brute) == 1e10)


def test_pruned_nearest_object_lonely_and_identical_boxes():
  rng = np.random.default_rng(0)
  other = _dense_objects(rng, 12, 3, 5.0, (100.0, 100.0))
  # Objects 3..11 sit exactly on object 2 (ties), object 1 is the only one at step 0, object 0 alone at step 1.
  for k in ("x", "y", "heading", "length", "width"):
    other[k] = other[k].at[3:].set(other[k][2])
  valid = np.ones((12, 3), bool)
  valid[2:, 0] = False
  valid[1:, 1] = False
  other["valid"] = jnp.asarray(valid)
  ego = {k: v[:3] for k, v in other.items()}
  self_mask = jnp.eye(3, 12, dtype=bool)
  brute = interaction.distance_to_nearest_object(ego, other, self_mask)
  pruned = interaction.distance_to_nearest_object(ego, other, self_mask, candidates=2)
  _close(pruned, brute, (100.0, 100.0))
  assert float(brute[0, 1]) == 1e10 and float(brute[1, 1]) == 1e10


def _random_edges(rng, origin):
  polys = []
  for i in range(14):
    n = int(rng.integers(2, 60))
    c = origin + rng.uniform(-40, 40, 2)
    a = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.4, n))
    xy = c + np.cumsum(np.stack([np.cos(a), np.sin(a)], -1) * rng.uniform(0.3, 3.0, (n, 1)), 0)
    p = np.concatenate([xy, rng.normal(0, 0.5, (n, 1))], -1)
    if i % 3 == 0:
      p[-1] = p[0]  # cyclic
    polys.append(p.astype(np.float32))
  xyz = np.concatenate(polys + [np.zeros((23, 3), np.float32)])
  poly = np.concatenate([np.full(len(p), i, np.int32) for i, p in enumerate(polys)] + [np.full(23, -1, np.int32)])
  return mf.road_edge_segments(jnp.asarray(xyz), jnp.asarray(poly))


@pytest.mark.parametrize("origin,block,candidates,group", [
    ((0.0, 0.0), 8, 2, 3), ((4200.0, -7300.0), 16, 4, 8), ((0.0, 0.0), 32, 8, 80), ((-9000.0, 500.0), 4, 1, 1)])
def test_grouped_road_edge_equals_brute_force(origin, block, candidates, group):
  rng = np.random.default_rng(block)
  origin = np.asarray(origin, np.float32)
  segs = _random_edges(rng, origin)
  K, T = 3, 20
  centre = origin + np.cumsum(rng.normal(0, 1.5, (K, T, 2)), 1)
  corners = centre[:, :, None, :] + rng.normal(0, 1.5, (K, T, 4, 2))
  z = rng.normal(0, 0.5, (K, T, 4, 1))
  corners = np.concatenate([corners, z], -1).astype(np.float32)
  valid = rng.random((K, T)) < 0.8
  corners[~valid] = 0.0  # invalid steps far away (padding) must not matter.
  c, v = jnp.asarray(corners), jnp.asarray(valid)
  brute, _ = mf.distance_to_road_edge(c, v, segs)
  search = mf.SearchConfig(prune=True, block=block, candidates=candidates, group=group)
  pruned, ok = jax.jit(lambda c, v, s: mf.distance_to_road_edge(c, v, s, search=search))(c, v, segs)
  assert bool(ok)
  _close(pruned, brute, origin)


def _reference_red_light(xy, valid, lanes, sig):
  """The plain form: nearest lane of every point, then the crossing test."""
  K, T = valid.shape
  seg, _ = mf.nearest_lane_segment(xy.reshape(-1, 2), lanes)
  cur_lane = lanes.lane_id[seg].reshape(K, T)
  rel = xy[:, :, None, :] - sig.seg_start[None]
  obj_t = mf._div_no_nan(rel[..., 0] * sig.seg_vec[None, ..., 0] + rel[..., 1] * sig.seg_vec[None, ..., 1],
                         sig.seg_len2[None])
  crossed = (obj_t < sig.stop_t[None])[:, :-1] & (obj_t > sig.stop_t[None])[:, 1:]
  hit = (valid[:, 1:, None] & (cur_lane[:, 1:, None] == sig.lane_id[None, None]) & sig.is_stop[None, 1:]
         & sig.lane_ok[None, None] & crossed)
  return jnp.any(hit, axis=-1)


@pytest.mark.parametrize("prune,chunk", [(False, 32), (True, 3), (True, 32)])
def test_red_light_only_crossing_steps_searched(prune, chunk):
  rng = np.random.default_rng(5)
  # A grid of short lanes (both directions); signals on many of them, changing state.
  polys, ids = [], []
  for j in range(12):
    y = j * 3.5  # forward (+x) lanes at even j, reverse lanes at odd j
    xs = np.linspace(0, 40, 41) if j % 2 == 0 else np.linspace(40, 0, 41)
    for s0 in (0, 20):
      p = np.stack([xs[s0:s0 + 21], np.full(21, y), np.zeros(21)], -1).astype(np.float32)
      polys.append(p)
      ids.append(100 + len(ids))
  xyz = np.concatenate(polys)
  poly = np.concatenate([np.full(len(p), i, np.int32) for i, p in enumerate(polys)])
  lid = np.concatenate([np.full(len(p), i, np.int32) for p, i in zip(polys, ids)])
  lanes = mf.lane_segments(jnp.asarray(xyz), jnp.asarray(poly), jnp.asarray(lid))
  T, L = 30, 10
  sig_ids = np.asarray(ids[:L], np.int32)
  state = rng.choice([1, 4, 6], (T, L))
  stop = np.stack([polys[i][10, :2] for i in range(L)])[None].repeat(T, 0).astype(np.float32)
  sig, _ = mf.signal_geometry(lanes, jnp.asarray(sig_ids), jnp.asarray(state), jnp.asarray(stop))
  # Agents driving along the lanes (both ways, some drifting across) through the stop points.
  K = 16
  lane_y = (rng.integers(0, 6, (K, 1)) * 3.5).astype(np.float32)  # rows of signalised lanes
  speed = rng.choice([-1.0, 1.0], (K, 1)) * rng.uniform(1.0, 2.5, (K, 1))
  xy = np.stack([rng.uniform(0, 40, (K, 1)) + speed * np.arange(T),
                 lane_y + np.cumsum(rng.normal(0, 0.1, (K, T)), 1)], -1).astype(np.float32)
  valid = jnp.asarray(rng.random((K, T)) < 0.9)
  search = mf.SearchConfig(prune=prune, block=4, candidates=2)
  ref = _reference_red_light(jnp.asarray(xy), valid, lanes, sig)
  got, ok = jax.jit(lambda q, v: mf.red_light_violation(q, v, lanes, sig, chunk=chunk, search=search))(
      jnp.asarray(xy), valid)
  assert bool(ok)
  assert int(np.sum(np.asarray(ref))) > 3  # the scene really has violations
  np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
