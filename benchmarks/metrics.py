"""bin/benchmark metrics: WOSAC metrics time per scenario (32 rollouts), JAX vs the official code.

  bin/benchmark metrics [--batch 16] [--no-official] [--rollouts 32]

Builds two synthetic WOMD-sized scenarios on a street grid (a "typical" one: 50 sim agents, 4 evaluated,
~5.3k road-edge points, ~10k surface-street lane points, 16 signalised lanes; and a 128-agent one with
9 evaluated agents, ~8k edge and ~16k lane points), times the jitted JAX metrics after compilation (compile time
reported apart), then a padded batch of `--batch` typical scenarios to project the 880-scenario 2%
validation split, then (when .venv-wosac exists) the official code on the same two scenarios in the
same run. The last line is `speedup_vs_official=<float>` (typical scene), or `nan` with a reason.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def make_scenario(sid: str, num_agents: int, num_eval: int, edge_points: int, lane_points: int, signals: int,
                  seed: int = 0, origin=(4200.0, -7300.0), streets: int = 3):
  """A WOMD-sized synthetic `scenario_pb2.Scenario`: a street grid with road edges along both kerbs
  (broken at the intersections, counter-clockwise), 2 lanes per direction cut into ~25 m lane pieces,
  signals on lanes entering intersections, and cars / pedestrians driving along the lanes."""
  from waymo_open_dataset.protos import map_pb2, scenario_pb2

  rng = np.random.default_rng(seed)
  ox, oy = origin
  sc = scenario_pb2.Scenario(scenario_id=sid, current_time_index=10, sdc_track_index=0)
  sc.timestamps_seconds.extend((np.arange(91) * 0.1).tolist())
  half, extent = 7.0, 150.0
  centers = np.linspace(-100.0, 100.0, streets)
  # Kerb pieces: (start xy, end xy), road on the left of the direction of travel.
  pieces = []
  cuts = np.concatenate([[-extent], np.ravel([[c - half, c + half] for c in centers]), [extent]]).reshape(-1, 2)
  for c in centers:
    for a, b in cuts:
      pieces.append(((a, c - half), (b, c - half)))   # lower kerb of a horizontal street, +x
      pieces.append(((b, c + half), (a, c + half)))   # upper kerb, -x
      pieces.append(((c + half, a), (c + half, b)))   # right kerb of a vertical street, +y
      pieces.append(((c - half, b), (c - half, a)))   # left kerb, -y
  total = sum(np.hypot(b[0] - a[0], b[1] - a[1]) for a, b in pieces)
  step = total / edge_points
  for p, (a, b) in enumerate(pieces):
    n = max(int(np.hypot(b[0] - a[0], b[1] - a[1]) / step), 2)
    mf = sc.map_features.add(id=10000 + p)
    for u in np.linspace(0.0, 1.0, n):
      wob = 0.15 * np.sin(7.0 * u + p)
      mf.road_edge.polyline.add(x=ox + a[0] + u * (b[0] - a[0]) + wob, y=oy + a[1] + u * (b[1] - a[1]) + wob, z=0.0)
  # Lanes: 4 per street (offsets +-1.75, +-5.25 m), direction by side, cut into ~25 m pieces.
  lanes = []
  for c in centers:
    for off in (-5.25, -1.75, 1.75, 5.25):
      sgn = 1.0 if off < 0 else -1.0
      for k in np.arange(-extent, extent, 25.0):
        a0, a1 = (k, k + 25.0) if sgn > 0 else (k + 25.0, k)
        lanes.append(((a0, c + off), (a1, c + off)))
        lanes.append(((c - off, a0), (c - off, a1)))
  lane_step = 25.0 * len(lanes) / lane_points
  for l, (a, b) in enumerate(lanes):
    mf = sc.map_features.add(id=20000 + l)
    mf.lane.type = map_pb2.LaneCenter.TYPE_SURFACE_STREET
    n = max(int(25.0 / lane_step), 2)
    for u in np.linspace(0.0, 1.0, n):
      mf.lane.polyline.add(x=ox + a[0] + u * (b[0] - a[0]), y=oy + a[1] + u * (b[1] - a[1]), z=0.0)
  t = np.arange(91) * 0.1
  horiz = [l for l in range(len(lanes)) if l % 2 == 0]
  for i in range(num_agents):
    l = horiz[(i * 7) % len(horiz)]
    (ax, ay), (bx, by) = lanes[l]
    d = np.sign(bx - ax)
    ped = i % 9 == 8
    v = rng.uniform(0.8, 1.6) if ped else rng.uniform(3.0, 12.0)
    x0 = ax + d * rng.uniform(0, 20.0)
    y0 = ay + (d * 8.5 if ped else 0.0)
    x = x0 + d * v * t
    y = y0 + 0.3 * np.sin(t * rng.uniform(0.3, 1.0) + i)
    head = np.arctan2(np.gradient(y), np.gradient(x))
    ln, wd, ht = (0.7, 0.7, 1.8) if ped else (rng.uniform(4, 5.2), rng.uniform(1.8, 2.1), 1.6)
    tr = sc.tracks.add(id=500 + 3 * i, object_type=2 if ped else 1)
    for k in range(91):
      tr.states.add(center_x=ox + x[k], center_y=oy + y[k], center_z=0.5, heading=head[k], velocity_x=d * v,
                    velocity_y=0.0, length=ln, width=wd, height=ht, valid=bool(k >= 3 or i % 5))
  for i in range(1, num_eval):
    sc.tracks_to_predict.add(track_index=i)
  for k in range(91):
    dms = sc.dynamic_map_states.add()
    for j in range(signals):
      (ax, ay), _ = lanes[j * 3 % len(lanes)]
      ls = dms.lane_states.add(lane=20000 + j * 3 % len(lanes), state=4 if (k // 20 + j) % 2 else 6)
      ls.stop_point.x, ls.stop_point.y = ox + ax, oy + ay
  return sc


def noisy_rollouts(scenarios, num_rollouts: int, seed: int = 0) -> dict:
  """Log futures plus smooth noise, in the project's rollout layout."""
  rng = np.random.default_rng(seed)
  S = len(scenarios)
  A = max(int(s.tracks.valid[:, 10].sum()) for s in scenarios)
  out = {k: np.zeros((S, num_rollouts, A, 80), np.float32) for k in ("x", "y", "z", "heading")}
  oid = np.full((S, A), -1, np.int64)
  for i, sc in enumerate(scenarios):
    idx = np.flatnonzero(sc.tracks.valid[:, 10])
    oid[i, :len(idx)] = sc.tracks.object_id[idx]
    for k, f in (("x", sc.tracks.x), ("y", sc.tracks.y), ("z", sc.tracks.z), ("heading", sc.tracks.heading)):
      out[k][i, :, :len(idx)] = f[idx, 11:][None]
    walk = np.cumsum(rng.normal(0, 0.1, (num_rollouts, len(idx), 80, 2)), 2).astype(np.float32)
    out["x"][i, :, :len(idx)] += walk[..., 0]
    out["y"][i, :, :len(idx)] += walk[..., 1]
  out["object_id"] = oid
  out["scenario_id"] = np.asarray([s.scenario_id for s in scenarios])
  return out


def _jax_time(scenes, rollouts, batch_size: int, repeats: int = 2) -> tuple[float, float]:
  """(compile + first call s, steady s per batch call) for one fixed-shape batch."""
  from decompgail_jax.metrics import evaluate as ev
  timings = {}
  ev.evaluate_rollouts(scenes, rollouts, "2025", batch_size=batch_size, timings=timings)
  first = timings["compile_s"]
  best = float("inf")
  for _ in range(repeats):
    tm = {}
    t0 = time.perf_counter()
    ev.evaluate_rollouts(scenes, rollouts, "2025", batch_size=batch_size, timings=tm)
    best = min(best, time.perf_counter() - t0)
  return first, best


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="benchmark metrics", description=__doc__.splitlines()[0])
  p.add_argument("--batch", type=int, default=16, help="typical scenarios in the projection batch")
  p.add_argument("--batch-size", type=int, default=4, help="scenes per jitted call in the projection")
  p.add_argument("--rollouts", type=int, default=32)
  p.add_argument("--no-official", action="store_true")
  a = p.parse_args(argv)
  import jax
  from decompgail_jax.data import tfrecord
  from decompgail_jax.data.scenario import parse_scenario
  from decompgail_jax.metrics import io as mio
  from decompgail_jax.metrics.scenes import scene_for_metrics
  from decompgail_jax.submission import save_rollouts_npz

  print(f"devices: {jax.devices()}  cpu_count={os.cpu_count()}")
  kinds = {
      "typical": dict(num_agents=50, num_eval=4, edge_points=5279, lane_points=10000, signals=16),
      "128-agent": dict(num_agents=128, num_eval=9, edge_points=8000, lane_points=16000, signals=24, streets=4),
  }
  protos = {k: make_scenario(f"bench-{k}", **v) for k, v in kinds.items()}
  parsed = {k: parse_scenario(v) for k, v in protos.items()}
  per_jax = {}
  for k, sc in parsed.items():
    scene = scene_for_metrics(sc)
    lay = noisy_rollouts([sc], a.rollouts)
    r = mio.match_rollouts(lay, 0, np.asarray(scene.agent_id), np.asarray(scene.agent_mask), sc.scenario_id)
    first, steady = _jax_time([scene], [r], 1)
    per_jax[k] = steady
    print(f"jax {k:10s}: compile+first {first:7.2f} s, per scenario {steady:7.3f} s ({a.rollouts} rollouts)")
  # Batch projection: `--batch` typical scenes, different seeds.
  batch_protos = [make_scenario(f"bench-b{i}", seed=i, **kinds["typical"]) for i in range(a.batch)]
  bparsed = [parse_scenario(p_) for p_ in batch_protos]
  bscenes = [scene_for_metrics(s) for s in bparsed]
  lay = noisy_rollouts(bparsed, a.rollouts)
  brs = [mio.match_rollouts(lay, i, np.asarray(s.agent_id), np.asarray(s.agent_mask), sc.scenario_id)
         for i, (s, sc) in enumerate(zip(bscenes, bparsed))]
  first, total = _jax_time(bscenes, brs, a.batch_size, repeats=1)
  per = total / a.batch
  print(f"jax batch   : {a.batch} typical scenarios, batch size {a.batch_size}: compile+first batch {first:.2f} s, "
        f"{total:.2f} s steady -> {per:.3f} s/scenario, projected 880 scenarios: {880 * per / 60:.1f} min")
  reason = ""
  if a.no_official:
    reason = "--no-official"
  else:
    from decompgail_jax.official import bridge
    if not bridge.official_env_available():
      reason = f"{bridge.VENV} missing (run bin/setup_official)"
  if reason:
    print(f"official: skipped ({reason})")
    print("speedup_vs_official=nan")
    return 0
  with tempfile.TemporaryDirectory() as d:
    path = os.path.join(d, "bench.tfrecord")
    tfrecord.write_tfrecord(path, [v.SerializeToString() for v in protos.values()])
    npz = os.path.join(d, "rollouts.npz")
    save_rollouts_npz(npz, noisy_rollouts(list(parsed.values()), a.rollouts))
    _, tm = bridge.time_official([path], npz, "2025", workers=1)
  per_off = {k: tm[f"bench-{k}"]["wall_s"] for k in kinds}
  for k in kinds:
    print(f"official {k:10s}: {per_off[k]:7.2f} s wall ({tm[f'bench-{k}'].get('cpu_s', float('nan')):.1f} s cpu), "
          f"speedup {per_off[k] / per_jax[k]:.1f}x")
  print(f"speedup_vs_official={per_off['typical'] / per_jax['typical']:.2f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
