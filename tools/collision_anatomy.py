"""Who collides in a policy's rollouts, and could it see what it hit? (docs/bc_recipe.md)

  .venv/bin/python tools/collision_anatomy.py --checkpoint bc_nano_synthetic --cache data/cache/validation \\
      [--num-scenes 32] [--num-rollouts 8] [--top-k 5] [--seed 17] [--set model.a2a_radius=60.0 ...]

Rolls the policy out (the study's top-k sampler) and, for every evaluated agent's first collision
(the WOSAC collision indicator), finds the partner (the nearest agent centre at that step) and
classifies the pair: same direction (headings within 0.5 rad; "rear-end" when the partner is ahead),
head-on (> 2.6 rad) or crossing. For rear-ends it prints the centre distance to the partner 1, 2
and 3 s before, against the model's agent-agent radius, and, from the logs of the same scenes, how
far a moving vehicle's same-lane leader usually is. --set overrides model fields at inference
(parameters unchanged), e.g. a wider agent graph.
"""
from __future__ import annotations

import argparse
import collections

import jax
import ml_collections
import numpy as np

from decompgail_jax.configlib import apply_overrides
from decompgail_jax.demo import pipeline as pl
from decompgail_jax.metrics import wosac
from decompgail_jax.models.policy import SmartPolicy
from decompgail_jax.models.presets import ModelConfig
from decompgail_jax.sim.config import RolloutConfig, rollout_config
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.train import checkpointing
from decompgail_jax.train.smart_task import load_vocabulary

TYPES = {1: "vehicle", 2: "pedestrian", 3: "cyclist"}
SAME_DIR, HEAD_ON = 0.5, 2.6  # rad


def _wrap(a):
  return np.angle(np.exp(1j * a))


def _leader_distances(scene, min_speed=8.0, lane_half_width=1.5):
  """Centre distances from moving log vehicles (> min_speed m/s) to their nearest same-lane leader,
  sampled every second of the future."""
  xyz, h = np.asarray(scene.agent_xyz), np.asarray(scene.agent_heading)
  val, typ, live = np.asarray(scene.agent_valid), np.asarray(scene.agent_proto_type), np.asarray(scene.agent_mask)
  out = []
  for t in range(11, min(91, xyz.shape[1]), 10):
    ok = live & val[:, t] & val[:, t - 1]
    for a in np.nonzero(ok & (typ == 1))[0]:
      if np.hypot(*(xyz[a, t, :2] - xyz[a, t - 1, :2])) * 10 < min_speed:
        continue
      d = xyz[:, t, :2] - xyz[a, t, :2]
      lon = np.cos(h[a, t]) * d[:, 0] + np.sin(h[a, t]) * d[:, 1]
      lat = -np.sin(h[a, t]) * d[:, 0] + np.cos(h[a, t]) * d[:, 1]
      lead = ok & (lon > 0) & (np.abs(lat) < lane_half_width) & (np.abs(_wrap(h[:, t] - h[a, t])) < SAME_DIR)
      lead[a] = False
      if lead.any():
        out.append(float(np.min(np.hypot(d[lead, 0], d[lead, 1]))))
  return out


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--cache", required=True)
  p.add_argument("--step", default="latest")
  p.add_argument("--num-scenes", type=int, default=32)
  p.add_argument("--num-rollouts", type=int, default=8)
  p.add_argument("--top-k", type=int, default=5)
  p.add_argument("--seed", type=int, default=17)
  p.add_argument("--set", nargs="*", default=[], metavar="model.FIELD=VALUE")
  a = p.parse_args()

  ckpt = checkpointing.resolve_checkpoint(a.checkpoint)
  steps, _ = checkpointing.list_steps(ckpt)
  step = steps[-1] if a.step == "latest" else int(a.step)
  config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(ckpt, step))
  apply_overrides(config, a.set, source="--set")
  vocab = load_vocabulary(config.tokens)
  mcfg = ModelConfig.from_config(config.model)
  rc = rollout_config()
  rc.num_rollouts, rc.top_k = a.num_rollouts, a.top_k
  scenes, _ = pl.load_eval_scenes(a.cache, a.num_scenes)
  params = checkpointing.restore_params(ckpt, step, vocab_hash=vocab.content_hash)
  rolls = pl.policy_rollouts(SmartPolicy(mcfg), params, agent_tok.vocab_table(vocab), scenes, a.num_rollouts,
                             a.seed, 2, rollout_cfg=RolloutConfig.from_config(rc), threads=2)
  features = jax.jit(lambda s, r: wosac.compute_features(s, r))

  agents = collections.Counter()
  colliding = collections.Counter()
  kinds = collections.Counter()
  before = {1: [], 2: [], 3: []}  # rear-ends: leader distance s seconds before the collision
  leaders = []
  for scene, r in zip(scenes, rolls):
    f = jax.tree.map(np.asarray, features(scene, r))
    x, y, h = np.asarray(r.x), np.asarray(r.y), np.asarray(r.heading)
    live = np.asarray(scene.agent_mask)
    typ = np.asarray(scene.agent_proto_type)
    leaders += _leader_distances(scene)
    for k, ai in enumerate(f.eval_index):
      if not f.eval_ok[k]:
        continue
      agents[TYPES.get(int(typ[ai]), "other")] += a.num_rollouts
      for rr in range(a.num_rollouts):
        hit = f.collision[1 + rr, k] & f.valid[k]
        if not hit.any():
          continue
        t = int(np.argmax(hit))
        colliding[TYPES.get(int(typ[ai]), "other")] += 1
        d = np.hypot(x[rr, :, t] - x[rr, ai, t], y[rr, :, t] - y[rr, ai, t])
        d[ai], d[~live] = np.inf, np.inf
        b = int(np.argmin(d))
        dh = abs(_wrap(h[rr, b, t] - h[rr, ai, t]))
        ahead = np.cos(h[rr, ai, t]) * (x[rr, b, t] - x[rr, ai, t]) + np.sin(h[rr, ai, t]) * (y[rr, b, t] - y[rr, ai, t])
        kind = ("rear-end (partner ahead)" if ahead > 0 else "rear-end (partner behind)") if dh < SAME_DIR else (
            "head-on" if dh > HEAD_ON else "crossing")
        kinds[kind] += 1
        if kind == "rear-end (partner ahead)":
          for s in before:
            if t - 10 * s >= 0:
              before[s].append(float(np.hypot(x[rr, b, t - 10 * s] - x[rr, ai, t - 10 * s],
                                               y[rr, b, t - 10 * s] - y[rr, ai, t - 10 * s])))
  radius = float(mcfg.a2a_radius)
  print(f"{a.checkpoint} step {step}, {a.num_scenes} scenes x {a.num_rollouts} rollouts, top-{a.top_k}, "
        f"agent-agent radius {radius:g} m, K {mcfg.k_agent_agent}")
  total = sum(colliding.values())
  print(f"collision rate {total / max(sum(agents.values()), 1):.3f}; by type: " + ", ".join(
      f"{t} {colliding[t] / agents[t]:.3f} ({agents[t] // a.num_rollouts} agents)" for t in sorted(agents)))
  print("first collisions by kind: " + ", ".join(f"{k} {v} ({v / max(total, 1):.0%})" for k, v in kinds.most_common()))
  for s, v in before.items():
    if v:
      print(f"rear-ends: partner {s} s before: median {np.median(v):.1f} m, beyond the radius {np.mean(np.array(v) > radius):.0%}")
  if leaders:
    L = np.array(leaders)
    print(f"log: moving vehicles (> 8 m/s) with a same-lane leader ({len(L)} samples): leader at "
          f"p10/p50/p90 {np.percentile(L, 10):.1f} / {np.median(L):.1f} / {np.percentile(L, 90):.1f} m, "
          f"beyond the radius {np.mean(L > radius):.0%}")


if __name__ == "__main__":
  main()
