"""Rendering of scenarios and rollouts: geometry, rollout alignment, pixel colours, PNG / GIF / MP4, bin/visualize."""
import os

import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib import colormaps
from matplotlib.colors import to_rgb

from decompgail_jax.cli import visualize
from decompgail_jax.data import tfrecord
from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.viz import animate, render, trajectories as tj

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
IDS = [100, 101, 102, 103]


def toy_proto(sid="toy0", num_steps=91):
  """A straight two-lane road: SDC (id 100) and a vehicle driving +x at 1 m/step, a pedestrian crossing,
  a cyclist invalid for its first 5 steps; a crosswalk, speed bump, driveway, stop sign and two signals
  (lane 1: STOP until step 29, GO until 59, then CAUTION; lane 2: ARROW_GO)."""
  from waymo_open_dataset.protos import scenario_pb2

  sc = scenario_pb2.Scenario()
  sc.scenario_id = sid
  sc.timestamps_seconds.extend([0.1 * t for t in range(num_steps)])
  sc.current_time_index = 10
  sc.sdc_track_index = 0
  types = [1, 1, 2, 3]
  for a in range(4):
    tr = sc.tracks.add()
    tr.id, tr.object_type = IDS[a], types[a]
    for t in range(num_steps):
      s = tr.states.add()
      if a == 2:
        s.center_x, s.center_y, s.heading = 5.0, -10.0 + 0.12 * t, np.pi / 2
      else:
        s.center_x, s.center_y, s.heading = -30.0 + t, -3.5 * a, 0.0
      s.length, s.width = (0.8, 0.8) if a == 2 else (4.5, 2.0)
      s.valid = not (a == 3 and t < 5)
  sc.tracks_to_predict.add(track_index=1)

  def pts(poly, xy):
    for x, y in xy:
      p = poly.add()
      p.x, p.y = x, y

  def feat(i):
    f = sc.map_features.add()
    f.id = i
    return f

  f = feat(1); f.lane.type = 2; pts(f.lane.polyline, [(-80, 0), (80, 0)])
  f = feat(2); f.lane.type = 2; pts(f.lane.polyline, [(-80, -3.5), (80, -3.5)])
  f = feat(3); f.road_line.type = 1; pts(f.road_line.polyline, [(-80, -1.75), (80, -1.75)])
  f = feat(4); f.road_line.type = 7; pts(f.road_line.polyline, [(-80, 1.75), (80, 1.75)])
  f = feat(5); f.road_edge.type = 1; pts(f.road_edge.polyline, [(-80, -5.5), (80, -5.5)])
  f = feat(6); f.road_edge.type = 1; pts(f.road_edge.polyline, [(-80, 5.5), (80, 5.5)])
  f = feat(7); pts(f.crosswalk.polygon, [(3, -5.5), (7, -5.5), (7, 5.5), (3, 5.5)])
  f = feat(8); pts(f.speed_bump.polygon, [(-20, -5), (-19, -5), (-19, 5), (-20, 5)])
  f = feat(9); pts(f.driveway.polygon, [(20, 5.5), (26, 5.5), (26, 12), (20, 12)])
  f = feat(10); f.stop_sign.lane.append(2); f.stop_sign.position.x, f.stop_sign.position.y = 1.0, -6.5
  for t in range(num_steps):
    d = sc.dynamic_map_states.add()
    ls = d.lane_states.add()
    ls.lane, ls.state = 1, (4 if t < 30 else (6 if t < 60 else 5))
    ls.stop_point.x, ls.stop_point.y = 2.0, 0.0
    ls = d.lane_states.add()
    ls.lane, ls.state = 2, 3
    ls.stop_point.x, ls.stop_point.y = 2.0, -3.5
  return sc


@pytest.fixture(scope="module")
def scenario():
  return parse_scenario(toy_proto())


def toy_rollouts(path, sids=("toyA", "toyB"), R=2, shift_y=0.0):
  """Rollouts of the toy scenes; agent slots permuted (ids 102, 100, 103, 101, pad) to test matching."""
  S, A, F = len(sids), 5, 80
  order = [102, 100, 103, 101]
  x = np.zeros((S, R, A, F), np.float32)
  y, h = np.zeros_like(x), np.zeros_like(x)
  f = np.arange(F)
  for k, oid in enumerate(order):
    a = IDS.index(oid)
    if a == 2:
      x[:, :, k], y[:, :, k], h[:, :, k] = 5.0, -10.0 + 0.12 * (11 + f), np.pi / 2
    else:
      x[:, :, k], y[:, :, k] = -19.0 + 0.5 * f, -3.5 * a + shift_y
  oid = np.full((S, A), -1, np.int64)
  oid[:, :4] = order
  reward = np.broadcast_to(np.linspace(0.0, 1.0, 16), (S, R, A, 16)).astype(np.float32)
  np.savez(path, x=x, y=y, z=np.zeros_like(x), heading=h, object_id=oid, scenario_id=np.array(sids), reward=reward,
           scene=np.full((S, R, A, 16), 0.9), inter=np.full((S, R, A, 80), 0.1))
  return path


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = tmp_path_factory.mktemp("vizdata")
  tfrecord.write_tfrecord(str(d / "scenes.tfrecord"), [toy_proto(s).SerializeToString() for s in ("toyA", "toyB")])
  toy_rollouts(str(d / "roll.npz"))
  return d


def pixel(fr: render.FrameRenderer, img: np.ndarray, x: float, y: float) -> np.ndarray:
  """The RGB (0..1) of the rendered image at world point (x, y)."""
  px, py = fr.painter.ax.transData.transform((x, y))
  return img[int(round(img.shape[0] - py)), int(round(px))] / 255.0


def test_box_corners_golden():
  # centre (1, 2), heading pi/2, length 4, width 2: front points +y, the left side is -x.
  # front-left = (1 - 1, 2 + 2) = (0, 4); front-right = (2, 4); rear-right = (2, 0); rear-left = (0, 0).
  c = render.box_corners([1.0], [2.0], [np.pi / 2], [4.0], [2.0])
  np.testing.assert_allclose(c[0], [[0, 4], [2, 4], [2, 0], [0, 0]], atol=1e-12)


def test_rollout_alignment_by_object_id(tmp_path, scenario):
  ro = tj.load_rollouts(toy_rollouts(str(tmp_path / "r.npz"), sids=("toy0",)))
  sim = tj.simulated_trajectories(scenario, ro, 0, 1)
  assert sim.num_steps == 91
  # history = the log; rollout step f is scenario step 11 + f: SDC (row 0, slot 1) at x = -19 + 0.5 f.
  np.testing.assert_array_equal(sim.x[:, :11], scenario.tracks.x[:, :11])
  np.testing.assert_allclose(sim.x[0, 11:], -19.0 + 0.5 * np.arange(80))
  np.testing.assert_allclose(sim.y[3, 11:], -10.5)                 # cyclist (id 103, slot 2): y = -3.5 * 3
  np.testing.assert_allclose(sim.heading[2, 11:], np.pi / 2, rtol=1e-6)  # pedestrian (slot 0)
  assert sim.valid[:, 11:].all() and not sim.valid[3, :5].any()
  # reward [.., 16] = linspace(0, 1, 16) held 5 steps each: step 11 + 5 k + j has value k / 15.
  v = tj.scalar_per_step(scenario, ro, 0, 0, "reward")
  assert np.isnan(v[:, :11]).all()
  np.testing.assert_allclose(v[1, 11:16], 0.0)
  np.testing.assert_allclose(v[1, 16 + 5 * 6:16 + 5 * 7], 7 / 15, rtol=1e-6)


def test_rollout_with_unknown_object_id_is_one_line_error(tmp_path, scenario):
  p = toy_rollouts(str(tmp_path / "r.npz"), sids=("toy0",))
  d = dict(np.load(p))
  d["object_id"] = d["object_id"].copy()
  d["object_id"][0, 0] = 999
  np.savez(p, **d)
  with pytest.raises(Exception, match="object_id 999 of scenario toy0"):
    tj.simulated_trajectories(scenario, tj.load_rollouts(p), 0, 0)


def test_pixels_log_only_sdc_is_solid_red(scenario):
  fr = render.FrameRenderer(scenario, radius=12.0, size_px=320)
  img = fr.render(20)
  # SDC at step 20 is at (-10, 0); sample its rear half (1.2 m behind the centre, clear of the heading tick).
  np.testing.assert_allclose(pixel(fr, img, -11.2, 0.3), to_rgb(render.SDC_COLOR), atol=0.02)
  # The signal of lane 1 at (2, 0) is STOP (red) at step 20, GO (green) at step 40.
  fr2 = render.FrameRenderer(scenario, radius=20.0, size_px=320)
  for step, color in ((12, render.SIGNAL_RED), (40, render.SIGNAL_GREEN)):
    fr2.painter.centre[:] = (0.0, 0.0)
    np.testing.assert_allclose(pixel(fr2, fr2.render(step), 2.0, 0.0), to_rgb(color), atol=0.03)


def test_pixels_simulated_solid_logged_transparent_and_colored(tmp_path, scenario):
  ro = tj.load_rollouts(toy_rollouts(str(tmp_path / "r.npz"), sids=("toy0",), shift_y=-20.0))
  sim = tj.simulated_trajectories(scenario, ro, 0, 0)
  values = tj.scalar_per_step(scenario, ro, 0, 0, "reward")
  coloring = render.scalar_coloring(values, cmap="viridis", vmin=0.0, vmax=1.0, label="reward")
  fr = render.FrameRenderer(scenario, sim, coloring, radius=15.0, size_px=400)
  step = 90                                   # rollout step 79: reward = 1.0 (last of 16 chunks)
  fr.painter.centre[:] = (15.0, -10.0)
  img = fr.render(step)
  # simulated SDC at (-19 + 0.5 * 79, -20) = (20.5, -20): solid viridis(1.0)
  np.testing.assert_allclose(pixel(fr, img, 19.3, -19.7), colormaps["viridis"](1.0)[:3], atol=0.02)
  # logged SDC at (-30 + 90, 0) = (60, 0) is out of view; the logged vehicle 101 is at (60, -3.5), also out.
  # Move the view to the log: alpha 0.3 red over the background.
  fr.painter.centre[:] = (60.0, 0.0)
  img = fr.render(step)
  bg = np.asarray(to_rgb(render.BACKGROUND))
  want = 0.3 * np.asarray(to_rgb(render.SDC_COLOR)) + 0.7 * bg
  np.testing.assert_allclose(pixel(fr, img, 58.8, 0.3), want, atol=0.03)


def test_ego_mode_colors(tmp_path, scenario):
  ro = tj.load_rollouts(toy_rollouts(str(tmp_path / "r.npz"), sids=("toy0",)))
  sim = tj.simulated_trajectories(scenario, ro, 0, 0)
  ego = tj.scalar_per_step(scenario, ro, 0, 0, "scene")[0]
  nb = tj.scalar_per_step(scenario, ro, 0, 0, "inter")
  c = render.ego_coloring(0, ego, nb, cmap="RdYlGn")
  fr = render.FrameRenderer(scenario, sim, c, radius=12.0, size_px=400)
  img = fr.render(50)                         # rollout step 39: SDC at (0.5, 0), vehicle 101 at (0.5, -3.5)
  cmap = colormaps["RdYlGn"]
  np.testing.assert_allclose(pixel(fr, img, -0.7, 0.3), cmap(0.9)[:3], atol=0.02)    # ego: scene realism
  np.testing.assert_allclose(pixel(fr, img, -0.7, -3.2), cmap(0.1)[:3], atol=0.02)   # neighbour: interaction
  # the ego's box edge (rear edge x = 0.5 - 2.25) is cyan
  np.testing.assert_allclose(pixel(fr, img, 0.5 - 2.25, 0.5), to_rgb(render.EGO_EDGE), atol=0.15)


def test_frame_size_fixed_and_even(scenario):
  fr = render.FrameRenderer(scenario, size_px=201)
  a, b = fr.render(0), fr.render(90)
  assert a.shape == b.shape == (202, 202, 3) and a.dtype == np.uint8
  assert not np.array_equal(a, b)             # the agents moved


def test_render_grid_png(tmp_path, scenario):
  out = tmp_path / "grid.png"
  render.render_grid([scenario] * 4, out, ncols=2, panel_px=100)
  assert out.read_bytes()[:8] == PNG_SIGNATURE
  assert iio.imread(out).shape == (210, 200, 3)   # 2 x 2 panels: width 2 * 100, height int(2 * 100 * 1.05)


def test_gif_and_mp4_frame_counts(tmp_path, data_dir):
  scen = parse_scenario(toy_proto("toyA"))
  ro = tj.load_rollouts(str(data_dir / "roll.npz"))
  fr = render.FrameRenderer(scen, tj.simulated_trajectories(scen, ro, 0, 0), size_px=96)
  assert animate.animate(fr, tmp_path / "a.gif") == 91
  frames = iio.imread(tmp_path / "a.gif", index=None)
  assert frames.shape == (91, 96, 96, 3)
  # 10 fps: 100 ms per frame, 9.1 s in all (Pillow would merge identical frames, keeping the total)
  durations = [iio.immeta(tmp_path / "a.gif", index=i)["duration"] for i in range(91)]
  assert sum(durations) == 9100
  assert animate.animate(fr, tmp_path / "a.mp4", steps=range(0, 91, 3)) == 31
  import imageio_ffmpeg
  reader = imageio_ffmpeg.read_frames(str(tmp_path / "a.mp4"))
  meta = next(reader)
  assert tuple(meta["size"]) == (96, 96) and sum(1 for _ in reader) == 31
  assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]


def _cli(argv, capsys):
  with pytest.raises(SystemExit) as e:
    from decompgail_jax.cli.common import run
    run(visualize.main, argv)
  out = capsys.readouterr()
  return e.value.code, out.out, out.err


def test_cli_png_and_gif(tmp_path, data_dir, capsys):
  glob = str(data_dir / "*.tfrecord")
  rc, out, err = _cli(["--rollouts", str(data_dir / "roll.npz"), "--scenarios", glob, "--out", str(tmp_path),
                       "--color", "reward", "--step", "10,90", "--size", "120"], capsys)
  assert rc == 0, err
  paths = out.split()
  assert [os.path.basename(p) for p in paths] == ["toyA_r0.png", "toyB_r0.png"]
  data = open(paths[0], "rb").read()
  assert data[:8] == PNG_SIGNATURE
  # 2 panels of 120 px plus 12 % for the colorbar: width int(240 * 1.12) = 268, height int(120 * 1.05) = 126
  assert iio.imread(paths[0]).shape == (126, 268, 3)
  rc, out, err = _cli(["--rollouts", str(data_dir / "roll.npz"), "--scenarios", glob, "--out", str(tmp_path),
                       "--format", "gif", "--max-scenarios", "1", "--rollout-index", "1", "--size", "96",
                       "--ego-color", "scene", "--neighbor-color", "inter"], capsys)
  assert rc == 0, err
  assert out.split() == [str(tmp_path / "toyA_r1.gif")]
  assert iio.imread(out.split()[0], index=None).shape[0] == 91
  rc, out, err = _cli(["--scenarios", glob, "--out", str(tmp_path / "log"), "--max-scenarios", "1", "--size", "64"],
                      capsys)
  assert rc == 0 and out.split() == [str(tmp_path / "log" / "toyA.png")]


@pytest.mark.parametrize("extra, message", [
    (["--format", "avi"], "--format 'avi': choose one of png, gif, mp4"),
    (["--color", "nope"], "field nope is missing"),
    (["--rollout-index", "5"], "--rollout-index 5"),
    (["--step", "95"], "--step 95: scenario toyA has steps 0..90"),
])
def test_cli_user_errors_are_one_line(tmp_path, data_dir, capsys, extra, message):
  rc, _, err = _cli(["--rollouts", str(data_dir / "roll.npz"), "--scenarios", str(data_dir / "*.tfrecord"),
                     "--out", str(tmp_path)] + extra, capsys)
  assert rc == 2 and message in err and len(err.strip().splitlines()) == 1


def test_cli_missing_scenario_id(tmp_path, data_dir, capsys):
  toy_rollouts(str(tmp_path / "r.npz"), sids=("toyA", "ghost"))
  rc, _, err = _cli(["--rollouts", str(tmp_path / "r.npz"), "--scenarios", str(data_dir / "*.tfrecord"),
                     "--out", str(tmp_path)], capsys)
  assert rc == 2 and "scenario_id ghost not found in" in err and len(err.strip().splitlines()) == 1


def test_cli_grid(tmp_path, data_dir, capsys):
  out = tmp_path / "docs" / "scenes.png"
  rc, stdout, err = _cli(["--scenarios", str(data_dir / "*.tfrecord"), "--grid", str(out), "--size", "100",
                          "--grid-cols", "2"], capsys)
  assert rc == 0, err
  assert stdout.split() == [str(out)]
  assert iio.imread(out).shape == (105, 200, 3)      # 1 row of 2 panels: 2 * 100 wide, int(100 * 1.05) high
