"""bin/visualize: top-down pictures and videos of logged scenarios and simulated rollouts.

  bin/visualize --scenarios 'data/val/*.tfrecord*' --out viz/             # the log only
  bin/visualize --rollouts runs/x/rollouts.npz --scenarios GLOB --out viz/ --color reward
  bin/visualize --rollouts FILE --scenarios GLOB --out viz/ --format mp4 --rollout-index 3
  bin/visualize --scenarios GLOB --max-scenarios 4 --grid docs/scenes.png     # one picture, 2 x 2
  bin/visualize --rollouts FILE --scenarios GLOB --out viz/ \\
      --ego-color scene_realism --neighbor-color interaction_realism     # the paper's Figures 6-7

PNG output is one row of frames per scenario (at --step, default: the current, a middle and the
last step); GIF / MP4 cover every step (11 history + 80 rollout steps at 10 Hz).
"""
from __future__ import annotations

import os


from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.errors import UserError

FORMATS = ("png", "gif", "mp4")


def _parse_steps(text: str | None) -> list[int] | None:
  if text is None:
    return None
  try:
    steps = [int(s) for s in text.split(",") if s.strip()]
  except ValueError:
    raise UserError(f"--step {text!r}: expected integers separated by commas, e.g. 10,50,90") from None
  if not steps or min(steps) < 0:
    raise UserError(f"--step {text!r}: expected non-negative steps")
  return steps


def build_parser():
  p = make_parser("visualize", __doc__.splitlines()[0])
  p.add_argument("--rollouts", help="rollout .npz (x, y, z, heading [S,R,A,80], object_id, scenario_id); "
                 "without it the logged scenarios are drawn")
  p.add_argument("--scenarios", required=True, help="glob of WOMD scenario TFRecord files")
  p.add_argument("--out", default=None, help="output directory (one file per scenario)")
  p.add_argument("--grid", default=None, help="instead: one PNG grid of all the scenes (at the first --step) to this file")
  p.add_argument("--grid-cols", type=int, default=2, help="columns of the --grid picture")
  p.add_argument("--format", default="png", help="png (frames), gif or mp4 (all steps)")
  p.add_argument("--color", default=None, help="colour simulated agents by this per-agent rollout array, e.g. reward")
  p.add_argument("--ego-color", default=None, help="ego mode: the SDC box (cyan edges) coloured by this array")
  p.add_argument("--neighbor-color", default=None, help="ego mode: the other agents coloured by this array")
  p.add_argument("--cmap", default=None, help="viridis or RdYlGn (default viridis; RdYlGn in ego mode)")
  p.add_argument("--vmin", type=float, default=None, help="colour range low end (default: data min; 0 in ego mode)")
  p.add_argument("--vmax", type=float, default=None, help="colour range high end (default: data max; 1 in ego mode)")
  p.add_argument("--rollout-index", type=int, default=0, help="which of the R rollouts to draw")
  p.add_argument("--max-scenarios", type=int, default=None, help="draw at most this many scenarios")
  p.add_argument("--step", default=None, help="PNG frame steps, comma separated (e.g. 10,50,90)")
  p.add_argument("--radius", type=float, default=70.0, help="half-width of the view around the SDC, metres")
  p.add_argument("--trail", type=int, default=10, help="trail length in steps")
  p.add_argument("--size", type=int, default=640, help="animation frame / PNG panel size in pixels")
  p.add_argument("--fps", type=float, default=10.0, help="animation frames per second")
  return p


def _check_args(args) -> None:
  if args.out is None and args.grid is None:
    raise UserError("--out DIR is required (or --grid FILE.png for one picture of all the scenes)")
  if args.grid is not None and args.format.lower() != "png":
    raise UserError(f"--grid writes one PNG; --format {args.format} does not apply")
  if args.grid_cols < 1:
    raise UserError(f"--grid-cols {args.grid_cols}: expected at least 1")
  args.format = args.format.lower()
  if args.format not in FORMATS:
    raise UserError(f"--format {args.format!r}: choose one of {', '.join(FORMATS)}")
  if args.cmap is not None and args.cmap not in ("viridis", "RdYlGn"):
    raise UserError(f"--cmap {args.cmap!r}: choose viridis or RdYlGn")
  ego_mode = args.ego_color is not None or args.neighbor_color is not None
  if (args.color or ego_mode) and not args.rollouts:
    raise UserError("--color / --ego-color / --neighbor-color colour simulated agents: they need --rollouts")
  if args.color and ego_mode:
    raise UserError("--color and --ego-color / --neighbor-color are exclusive: pick one colouring")
  if ego_mode and (args.ego_color is None or args.neighbor_color is None):
    raise UserError("ego mode needs both --ego-color and --neighbor-color")
  if args.max_scenarios is not None and args.max_scenarios < 1:
    raise UserError(f"--max-scenarios {args.max_scenarios}: expected at least 1")
  if args.radius <= 0 or args.size < 64 or args.fps <= 0 or args.trail < 0:
    raise UserError("--radius, --fps must be > 0, --size >= 64 and --trail >= 0")


def _coloring(args, scenario, rollouts, s, r):
  from decompgail_jax.viz import render, trajectories as tj

  if args.color:
    v = tj.scalar_per_step(scenario, rollouts, s, r, args.color)
    return render.scalar_coloring(v, cmap=args.cmap or "viridis", label=args.color, vmin=args.vmin, vmax=args.vmax)
  if args.ego_color:
    ego = tj.scalar_per_step(scenario, rollouts, s, r, args.ego_color)
    nb = tj.scalar_per_step(scenario, rollouts, s, r, args.neighbor_color)
    row = scenario.sdc_track_index
    return render.ego_coloring(row, ego[row], nb, cmap=args.cmap or "RdYlGn",
                               vmin=0.0 if args.vmin is None else args.vmin,
                               vmax=1.0 if args.vmax is None else args.vmax,
                               label=f"{args.ego_color} (ego) / {args.neighbor_color}")
  return None


def _default_steps(num_steps: int, current: int) -> list[int]:
  return sorted({current, (current + num_steps - 1) // 2, num_steps - 1})


def _grid(args, jobs, rollouts, steps_arg) -> int:
  from decompgail_jax.viz import render, trajectories as tj

  r = args.rollout_index
  scenes, sims, colorings, steps = [], [], [], []
  for sc, s in jobs:
    sim = tj.simulated_trajectories(sc, rollouts, s, r) if rollouts is not None else None
    num_steps = sim.num_steps if sim is not None else sc.num_steps
    step = steps_arg[0] if steps_arg else (num_steps - 1 if sim is not None else sc.current_time_index)
    if step >= num_steps:
      raise UserError(f"--step {step}: scenario {sc.scenario_id} has steps 0..{num_steps - 1}")
    scenes.append(sc)
    sims.append(sim)
    colorings.append(_coloring(args, sc, rollouts, s, r) if rollouts is not None else None)
    steps.append(step)
  img = render.render_panels(scenes, sims, colorings, steps, ncols=min(args.grid_cols, len(scenes)),
                             radius=args.radius, trail=args.trail, panel_px=args.size)
  print(render.save_png(args.grid, img))
  return 0


def main(argv) -> int:
  args = build_parser().parse_args(argv)
  _check_args(args)
  from tqdm import tqdm

  from decompgail_jax.viz import animate, render, sources, trajectories as tj

  steps_arg = _parse_steps(args.step)
  files = sources.expand_glob(args.scenarios)
  rollouts = None
  if args.rollouts:
    rollouts = tj.load_rollouts(args.rollouts)
    if not 0 <= args.rollout_index < rollouts.num_rollouts:
      raise UserError(f"--rollout-index {args.rollout_index}: {args.rollouts} holds rollouts 0..{rollouts.num_rollouts - 1}")
    for key in (args.color, args.ego_color, args.neighbor_color):
      if key and key not in rollouts.scalars:
        raise UserError(f"{args.rollouts}: field {key} is missing or not shaped [S, R, A, K] "
                        f"(per-agent scalars: {', '.join(sorted(rollouts.scalars)) or 'none'})")
    n = rollouts.num_scenarios if args.max_scenarios is None else min(args.max_scenarios, rollouts.num_scenarios)
    ids = [str(i) for i in rollouts.scenario_id[:n]]
    found = sources.find_scenarios(files, ids)
    jobs = [(found[sid], s) for s, sid in enumerate(ids)]
  else:
    jobs = []
    for sc in sources.iter_scenarios(files):
      jobs.append((sc, None))
      if args.max_scenarios is not None and len(jobs) >= args.max_scenarios:
        break
  r = args.rollout_index
  if args.grid is not None:
    return _grid(args, jobs, rollouts, steps_arg)
  os.makedirs(args.out, exist_ok=True)
  written = []
  bar = tqdm(total=len(jobs), desc="visualize", unit="scenario", disable=None)
  for sc, s in jobs:
    sim = tj.simulated_trajectories(sc, rollouts, s, r) if rollouts is not None else None
    coloring = _coloring(args, sc, rollouts, s, r) if rollouts is not None else None
    num_steps = sim.num_steps if sim is not None else sc.num_steps
    stem = f"{sc.scenario_id}_r{r}" if rollouts is not None else sc.scenario_id
    if args.format == "png":
      steps = steps_arg or _default_steps(num_steps, sc.current_time_index)
      bad = [t for t in steps if t >= num_steps]
      if bad:
        raise UserError(f"--step {bad[0]}: scenario {sc.scenario_id} has steps 0..{num_steps - 1}")
      img = render.render_strip(sc, steps, sim, coloring, radius=args.radius, trail=args.trail, panel_px=args.size)
      path = render.save_png(os.path.join(args.out, stem + ".png"), img)
    else:
      renderer = render.FrameRenderer(sc, sim, coloring, radius=args.radius, trail=args.trail, size_px=args.size)
      path = os.path.join(args.out, f"{stem}.{args.format}")
      animate.animate(renderer, path, fmt=args.format, fps=args.fps)
    written.append(path)
    bar.update(1)
  bar.close()
  for p in written:
    print(p)
  return 0


if __name__ == "__main__":
  run(main)
