"""Golden numbers for the WOSAC metric features and estimators on tiny hand-made inputs (wosac.md 3-4)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decompgail_jax.metrics import config, estimators, interaction, kinematics, map_features as mf


def _boxes(xs, ys, hs, l=4.0, w=2.0):
  n = len(xs)
  f = lambda v: jnp.asarray(np.asarray(v, np.float32).reshape(n, 1))
  return dict(x=f(xs), y=f(ys), heading=f(hs), length=f([l] * n), width=f([w] * n), valid=jnp.ones((n, 1), bool))


@pytest.mark.parametrize("x2,y2,h2,expected", [
    # r = 0.7 * min(4, 2) / 2 = 0.7; cores 2.6 x 0.6. Gap 10 - 2.6 = 7.4 -> 7.4 - 2 * 0.7 = 6.0.
    (10.0, 0.0, 0.0, 6.0),
    # Cores 0.4 apart: 0.4 - 1.4 = -1.0 (rounded corners overlap).
    (3.0, 0.0, 0.0, -1.0),
    # Cores overlap: penetration min(2.6 - 1, 0.6) = 0.6 -> -0.6 - 1.4 = -2.0.
    (1.0, 0.0, 0.0, -2.0),
    # Corner to corner: core corners (1.3, 0.3) and (8.7, 9.7): hypot(7.4, 9.4) - 1.4.
    (10.0, 10.0, 0.0, float(np.hypot(7.4, 9.4) - 1.4)),
    # Other rotated 90 deg at (0, 5): its core spans y in [3.7, 6.3]; gap 3.7 - 0.3 = 3.4 -> 2.0.
    (0.0, 5.0, np.pi / 2, 2.0),
])
def test_box_distance_golden(x2, y2, h2, expected):
  b = _boxes([0.0, x2], [0.0, y2], [0.0, h2])
  ego = {k: v[:1] for k, v in b.items()}
  d = interaction.distance_to_nearest_object(ego, b, jnp.asarray([[True, False]]))
  np.testing.assert_allclose(float(d[0, 0]), expected, atol=2e-6)


def test_box_distance_invalid_other_and_self():
  b = _boxes([0.0, 3.0], [0.0, 0.0], [0.0, 0.0])
  b["valid"] = jnp.asarray([[True], [False]])
  ego = {k: v[:1] for k, v in b.items()}
  d = interaction.distance_to_nearest_object(ego, b, jnp.asarray([[True, False]]))
  assert float(d[0, 0]) == pytest.approx(1e10)  # self +1e10, the only other is invalid -> 1e10.


def _ttc(other_xy, other_h, speed_e=10.0, speed_o=5.0, other_valid=True):
  e = dict(x=jnp.zeros((1, 1)), y=jnp.zeros((1, 1)), heading=jnp.zeros((1, 1)), length=jnp.full((1, 1), 4.0),
           width=jnp.full((1, 1), 2.0), speed=jnp.full((1, 1), speed_e))
  o = dict(x=jnp.asarray([[0.0], [other_xy[0]]]), y=jnp.asarray([[0.0], [other_xy[1]]]),
           heading=jnp.asarray([[0.0], [other_h]]), length=jnp.full((2, 1), 4.0), width=jnp.full((2, 1), 2.0),
           speed=jnp.asarray([[speed_e], [speed_o]]), valid=jnp.asarray([[True], [other_valid]]))
  return float(interaction.time_to_collision(e, o)[0, 0])


def test_ttc_following_golden():
  # long_dist = 20 - 4/2 - 4/2 = 16 m, rel speed 10 - 5 = 5 m/s -> 3.2 s.
  assert _ttc((20.0, 0.0), 0.0) == pytest.approx(3.2, abs=1e-6)
  # Far ahead: 16 + 40 = 56 m / 5 m/s = 11.2 s -> capped at 5.0.
  assert _ttc((60.0, 0.0), 0.0) == pytest.approx(5.0)
  # Lateral offset 3 m: lat_overlap = 3 - 1 - 1 = 1 > 0, not following -> 5.0.
  assert _ttc((20.0, 3.0), 0.0) == pytest.approx(5.0)
  # Slower ego: rel speed <= 0 -> 5.0; invalid other -> 5.0.
  assert _ttc((20.0, 0.0), 0.0, speed_e=4.0) == pytest.approx(5.0)
  assert _ttc((20.0, 0.0), 0.0, other_valid=False) == pytest.approx(5.0)
  # Unwrapped yaw difference: heading 2 pi is "misaligned" (|2 pi - 0| > 75 deg) -> 5.0.
  assert _ttc((20.0, 0.0), 2 * np.pi) == pytest.approx(5.0)
  # Small overlap: yaw 20 deg, lat_off = 2 sin 20 + 1 cos 20 = 1.624; at |y| = 1 + 1.624 - 0.2 the
  # lat_overlap is -0.2 (> -0.5) and the yaw > 10 deg -> not following.
  a = np.radians(20.0)
  assert _ttc((20.0, 1.0 + 2 * np.sin(a) + np.cos(a) - 0.2), a) == pytest.approx(5.0)
  # Same overlap with yaw 5 deg (<= 10 deg) follows: long_dist = 20 - 2 - (2 cos 5 + sin 5), / 5 m/s.
  a = np.radians(5.0)
  want = (20.0 - 2.0 - (2 * np.cos(a) + np.sin(a))) / 5.0
  assert _ttc((20.0, 1.0 + 2 * np.sin(a) + np.cos(a) - 0.2), a) == pytest.approx(want, abs=1e-5)


def test_kinematics_constant_velocity():
  t = np.arange(91, dtype=np.float32) * np.float32(0.1)
  x = jnp.asarray(10.0 * t)[None]
  zero = jnp.zeros_like(x)
  speed, accel, dh, d2h = kinematics.kinematic_features(x, zero, zero, zero)
  s, a = np.asarray(speed[0]), np.asarray(accel[0])
  assert np.isnan(s[0]) and np.isnan(s[-1]) and np.isnan(a[:2]).all() and np.isnan(a[-2:]).all()
  np.testing.assert_allclose(s[1:-1], 10.0, rtol=1e-4)   # (x[t+1] - x[t-1]) / 2 / 0.1
  np.testing.assert_allclose(a[2:-2], 0.0, atol=0.05)
  # Heading differences wrap: +179 deg -> -179 deg is a +2 deg step, i.e. 0.01745 rad / 0.1 s.
  h = jnp.asarray(np.radians([179.0, -179.0, -177.0], dtype=np.float32))[None]
  dh = kinematics.kinematic_features(h * 0, h * 0, h * 0, h)[2]
  np.testing.assert_allclose(float(dh[0, 1]), np.radians(2.0) / 0.1, rtol=1e-4)


def test_kinematic_validity_padding():
  v = jnp.asarray([[True] * 80])
  sv, av = kinematics.kinematic_validity(v)
  assert not sv[0, 0] and not sv[0, 79] and bool(sv[0, 1:79].all())
  assert not av[0, :2].any() and not av[0, 78:].any() and bool(av[0, 2:78].all())


def test_histogram_edges_float32_not_linspace():
  f = config.load_config("2025").feature("linear_acceleration")
  e = estimators.histogram_edges(f.min_val, f.max_val, f.num_bins)
  # delta = float32(24) / float32(11); edge k = -12 + k * delta in float32, the last edge is exactly 12.
  delta = np.float32(24.0) / np.float32(11.0)
  np.testing.assert_array_equal(e[1:-1], np.float32(-12.0) + np.arange(1, 11, dtype=np.float32) * delta)
  assert e[-1] == np.float32(12.0) and e[0] == np.float32(-12.0)
  lin = np.linspace(-12.0, 12.0, 12).astype(np.float32)
  assert (e != lin).sum() == 7  # e.g. edge 4: -1.090909 (tf.linspace) vs -1.0909091 (np.linspace).
  # A value between the two versions of edge 4 lands in bin 3 here (np.linspace would say bin 4).
  v = np.float32(lin[4]) if lin[4] < e[4] else np.nextafter(e[4], np.float32(-np.inf))
  assert int(estimators.bin_index(jnp.asarray([v]), f)[0]) == 3


def test_histogram_nan_in_last_bin_and_clipping():
  f = config.load_config("2025").feature("linear_speed")  # [0, 25], 10 bins, pseudocount 0.1.
  b = estimators.bin_index(jnp.asarray([np.nan, -3.0, 0.0, 25.0, 99.0, 2.5]), f)
  assert b.tolist() == [9, 0, 0, 9, 9, 1]
  # 10 sim samples all NaN: counts [0 x 9, 10] + 0.1 -> p(last bin) = 10.1 / 11.
  ll = estimators.histogram_log_likelihood(f, jnp.asarray([[25.0, 1.0]]), jnp.full((1, 10), np.nan))
  np.testing.assert_allclose(np.exp(np.asarray(ll[0])), [10.1 / 11.0, 0.1 / 11.0], rtol=1e-6)


def test_bernoulli_no_violation_value():
  f = config.load_config("2025").feature("traffic_light_violation")
  assert f.pseudocount == pytest.approx(0.001)
  ll = estimators.bernoulli_log_likelihood(f, jnp.zeros((3,), bool), jnp.zeros((32, 3), bool))
  # p = (32 + 0.001) / (32 + 0.002) for every object -> exp(mean) = 0.99996875 (official prints 0.99996877).
  np.testing.assert_allclose(float(jnp.exp(jnp.mean(ll))), 32.001 / 32.002, rtol=2e-7)
  # One rollout in 32 collides, log does not: p(False) = 31.001 / 32.002.
  sim = jnp.zeros((32, 1), bool).at[0, 0].set(True)
  np.testing.assert_allclose(float(jnp.exp(estimators.bernoulli_log_likelihood(f, jnp.zeros((1,), bool), sim)[0])),
                             31.001 / 32.002, rtol=1e-6)


def test_config_2024_weights():
  c24, c25 = config.load_config("2024"), config.load_config("2025")
  assert c24.feature("distance_to_road_edge").weight == pytest.approx(0.1)
  assert c24.feature("traffic_light_violation").weight == 0.0
  assert c25.feature("distance_to_road_edge").weight == pytest.approx(0.05)
  assert sum(c25.weights.values()) == pytest.approx(1.0, abs=1e-7)


def _edges(polys):
  xyz = np.concatenate([np.asarray(p, np.float32) for p in polys])
  poly = np.concatenate([np.full(len(p), i, np.int32) for i, p in enumerate(polys)])
  return xyz, poly


def test_road_edge_left_right_golden():
  xyz, poly = _edges([[(-10.0, 0.0, 0.0), (0.0, 0.0, 0.0), (10.0, 0.0, 0.0)]])  # road on the left (y > 0).
  segs = mf.road_edge_segments(jnp.asarray(xyz), jnp.asarray(poly))
  q = jnp.asarray([[0.5, 2.0, 0.0], [3.0, -3.0, 0.0], [1.0, 1.0, 1.0], [14.0, 3.0, 0.0]], jnp.float32)
  d, _ = mf.signed_distance_to_road_edge(q, segs)
  # Left of the edge: -2 (on road); right: +3 (off road); z = 1 changes the selection metric only: -1;
  # beyond the end (t > 1) the 2D distance to the end point, hypot(4, 3) = 5, sign n = -1 (left).
  np.testing.assert_allclose(np.asarray(d), [-2.0, 3.0, -1.0, -5.0], atol=1e-6)
  # A box at (0, 5), 4 x 2: corners at y = 4 and 6 -> the max over corners is -4.
  cx, cy = interaction.box_corners(jnp.asarray([[0.0]]), jnp.asarray([[5.0]]), jnp.asarray([[4.0]]),
                                   jnp.asarray([[2.0]]), jnp.asarray([[0.0]]))
  corners = jnp.stack([cx, cy, jnp.zeros_like(cx)], -1)
  out, _ = mf.distance_to_road_edge(corners, jnp.asarray([[True]]), segs)
  np.testing.assert_allclose(float(out[0, 0]), -4.0, atol=1e-6)
  out, _ = mf.distance_to_road_edge(corners, jnp.asarray([[False]]), segs)
  assert float(out[0, 0]) == pytest.approx(-1e10)


def _dense_reference(q, polys):
  """The official padded computation (map_metric_features._compute_signed_distance_to_polylines) in numpy."""
  P, M = len(polys), max(len(p) for p in polys)
  pl = np.zeros((P, M, 4), np.float32)
  for i, p in enumerate(polys):
    pl[i, :len(p), :3] = p
    pl[i, :len(p), 3] = 1.0
  cyc = np.array([np.sum((np.float32(p[0]) - np.float32(p[-1])) ** 2) < 1.0 for p in np.asarray(polys, object)])
  pv = pl[:, :, 3] > 0
  sv = pv[:, :-1] & pv[:, 1:]
  s, e = pl[None, :, :-1, :3], pl[None, :, 1:, :3]
  stp = q[:, None, None] - s
  ste = e - s
  num = (stp[..., :2] * ste[..., :2]).sum(-1)
  den = (ste[..., :2] ** 2).sum(-1)
  t = np.where(den == 0, 0, num / np.where(den == 0, 1, den))
  n = np.sign(stp[..., 0] * ste[..., 1] - stp[..., 1] * ste[..., 0])
  r = stp - ste * np.clip(t, 0, 1)[..., None]
  d3 = np.linalg.norm(r * np.array([1, 1, 3], np.float32), axis=-1)
  d2 = np.linalg.norm(r[..., :2], axis=-1)
  pad = np.concatenate([ste[:, :, -1:, :2], ste[..., :2], ste[:, :, :1, :2]], axis=-2)
  conv = (pad[..., :-1, 0] * pad[..., 1:, 1] - pad[..., :-1, 1] * pad[..., 1:, 0]) > 0
  c = cyc[None, :, None]
  n_prior = np.concatenate([np.where(c, n[..., -1:], n[..., :1]), n[..., :-1]], -1)
  n_next = np.concatenate([n[..., 1:], np.where(c, n[..., :1], n[..., -1:])], -1)
  pv_prior = np.concatenate([np.where(cyc[:, None], sv[:, -1:], sv[:, :1]), sv[:, :-1]], -1)
  pv_next = np.concatenate([sv[:, 1:], np.where(cyc[:, None], sv[:, :1], sv[:, -1:])], -1)
  before = np.where(conv[..., :-1], np.maximum(n, n_prior), np.minimum(n, n_prior))
  after = np.where(conv[..., 1:], np.maximum(n, n_next), np.minimum(n, n_next))
  sign = np.where((t < 0) & pv_prior[None], before, np.where((t > 1) & pv_next[None], after, n))
  Q = q.shape[0]
  d3 = np.where(sv[None], d3, 1e10).reshape(Q, -1)
  d2 = np.where(sv[None], d2, 1e10).reshape(Q, -1)
  j = np.argmin(d3, -1)
  return sign.reshape(Q, -1)[np.arange(Q), j] * d2[np.arange(Q), j]


def _random_polys(rng):
  def ring(cx, cy, r, n, close=True):
    a = np.linspace(0, 2 * np.pi, n, endpoint=not close) if not close else np.linspace(0, 2 * np.pi, n)
    rad = r * (1 + 0.3 * rng.random(n))
    pts = np.stack([cx + rad * np.cos(a), cy + rad * np.sin(a), rng.normal(0, 0.5, n)], -1)
    if close:
      pts[-1] = pts[0]
    return pts.astype(np.float32)
  polys = [ring(0, 0, 20, 41),                      # cyclic, max length: the wrap-around applies.
           ring(30, 5, 8, 17),                      # cyclic but shorter: plain n at its ends.
           np.stack([np.linspace(-40, 40, 23), rng.normal(-25, 2, 23), rng.normal(0, 1, 23)], -1).astype(np.float32),
           ring(-30, 20, 6, 41)[::-1].copy(),       # cyclic, max length, clockwise.
           np.asarray([[5, 30, 0], [6, 31, 0]], np.float32)]
  return polys


@pytest.mark.parametrize("prune", [False, True])
def test_road_edge_flat_matches_dense_official_layout(prune):
  rng = np.random.default_rng(3)
  polys = _random_polys(rng)
  q = np.concatenate([rng.uniform(-45, 45, (600, 2)), rng.normal(0, 1, (600, 1))], -1).astype(np.float32)
  ref = _dense_reference(q, polys)
  xyz, poly = _edges(polys)
  # Extra padding after the real points must not change anything (M comes from the real polylines).
  xyz = np.concatenate([xyz, np.zeros((37, 3), np.float32)])
  poly = np.concatenate([poly, np.full(37, -1, np.int32)])
  segs = jax.jit(mf.road_edge_segments)(jnp.asarray(xyz), jnp.asarray(poly))
  search = mf.SearchConfig(prune=prune, block=8, candidates=2)
  got, ok = jax.jit(lambda q, s: mf.signed_distance_to_road_edge(q, s, search))(jnp.asarray(q), segs)
  assert bool(ok.all())
  np.testing.assert_allclose(np.asarray(got), ref, atol=1e-5)
  assert (np.sign(np.asarray(got)) != np.sign(ref)).sum() == 0


def _lanes(polys, ids):
  xyz, poly = _edges(polys)
  lid = np.concatenate([np.full(len(p), i, np.int32) for p, i in zip(polys, ids)])
  return mf.lane_segments(jnp.asarray(xyz), jnp.asarray(poly), jnp.asarray(lid))


def _line(x0, x1, n, y=0.0):
  return np.stack([np.linspace(x0, x1, n), np.full(n, y), np.zeros(n)], -1).astype(np.float32)


@pytest.mark.parametrize("state,expected", [(4, True), (1, True), (6, False), (7, False)])
def test_red_light_crossing(state, expected):
  # Entry lane 100 ends at the stop point (0, 0) where lane 101 (signalised) starts; both 21 points,
  # so no phantom segment exists. The object goes from x = -1 (step 0) to x = +1 (step 1).
  lanes = _lanes([_line(-20, 0, 21), _line(0, 20, 21)], [100, 101])
  sig, ok = mf.signal_geometry(lanes, jnp.asarray([101]), jnp.full((2, 1), state), jnp.zeros((2, 1, 2)))
  xy = jnp.asarray([[[-1.0, 0.2], [1.0, 0.2]]])
  viol, _ = mf.red_light_violation(xy, jnp.ones((1, 2), bool), lanes, sig)
  # STOP (4) and ARROW_STOP (1) count, GO (6) and FLASHING_STOP (7) do not.
  assert bool(viol[0, 0]) is expected


def test_red_light_phantom_segment_and_plus_bug():
  # A short lane (3 points) next to a long one: its phantom segment runs from its last point to (0, 0).
  lanes = _lanes([_line(100, 120, 30), _line(90, 92, 3, y=5.0)], [7, 8])
  valid = np.asarray(lanes.valid)
  assert valid.tolist() == [True] * 29 + [False] + [True] * 3  # the max-length lane has no phantom.
  np.testing.assert_array_equal(np.asarray(lanes.end)[-1], [0.0, 0.0])
  # '+' distance. Lane 7 has points every 20/29 = 0.6897 m: slot 1 starts at 100.690, slot 2 at 101.379.
  # p = (101, 0.3) projects onto slot 1 (true distance 0.3), but the official search measures
  # |(p - s) + t (e - s)| = hypot(2 * 0.310, 0.3) = 0.689 there, and |p - s| = hypot(0.379, 0.3) = 0.483
  # for slot 2 (t < 0): slot 2 wins.
  seg, _ = mf.nearest_lane_segment(jnp.asarray([[101.0, 0.3]]), lanes)
  assert int(seg[0]) == 2
  seg, _ = mf.nearest_lane_segment(jnp.asarray([[101.0, 0.3]]), lanes, mf.SearchConfig(prune=True, block=4, candidates=1))
  assert int(seg[0]) == 2
  # The phantom slot 32 ((92, 5) -> (0, 0)) is a real candidate: for p = (93, 5.5) its t < 0, so its
  # distance is |p - s| = hypot(1, 0.5) = 1.118, while slot 31 ((91, 5) -> (92, 5)) has t = 2 -> clip 1
  # and |(2, 0.5) + (1, 0)| = 3.04: slot 32 wins.
  seg, _ = mf.nearest_lane_segment(jnp.asarray([[93.0, 5.5]]), lanes)
  assert int(seg[0]) == 32
