"""bin/ship_policy: a BC workdir's checkpoint -> a params-only policy shipped in the package.

  bin/ship_policy --workdir runs/bc_shipped --step 1200 --name bc_nano_synthetic \\
                  --eval runs/bc_shipped/closed_loop32 --curve runs/bc_shipped/closed_loop8 \\
                  --command "bin/train_bc ..." --train-seconds 4900

Writes `decompgail_jax/assets/<name>/`: `checkpoints/<step>/` (Orbax: state = {"params"}, the
run's config with the vocabulary named as the packaged file, meta with its hash), `card.json`
(vocabulary hash, code commit, command, training time, parameter count, and the loss on a fixed
validation batch that tests/test_pretrained.py recomputes), `eval.json` (the closed-loop
evaluation of the shipped step and of the baselines, from a bin/eval_policy folder),
`learning_curve.{json,png}` (the training log's loss / accuracy and the closed-loop evaluations of
the checkpoints in the --curve folder) and `MODEL_CARD.md`, all from these.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess

from decompgail_jax.cli.common import make_parser, run

# The fixed validation batch of the card: synthetic validation scenes regenerated from (seed, split, index).
CHECK_SCENES = {"seed": 0, "split": "val", "indices": [0, 1], "max_tracks": 32}


def check_batch(config):
  """The card's fixed validation batch (a loader `Batch`) for the data section of `config`."""
  import numpy as np

  from decompgail_jax.data import preprocess as prep, scenario as scn
  from decompgail_jax.data.loader import Batch, stack_scenes
  from decompgail_jax.data.synthetic.generate import generate_scenario
  c = CHECK_SCENES
  scenes = [prep.build_scene(scn.parse_scenario(generate_scenario(c["seed"], i, c["split"], max_tracks=c["max_tracks"])),
                             config.data, scenario_index=i)[0] for i in c["indices"]]
  return Batch(scene=stack_scenes(scenes), mask=np.ones(len(scenes), bool))


def check_loss(config, params) -> dict:
  """val_loss / val_accuracy of `params` on `check_batch` (deterministic: no dropout, no train mask)."""
  import jax

  from decompgail_jax.train import bc, smart_task
  from decompgail_jax.train.task import DataSpec
  task = smart_task.make_task(config, DataSpec(host_batch=len(CHECK_SCENES["indices"])))
  batch = check_batch(config)
  kw = dict(predict=task.predict, label_smoothing=float(config.train.label_smoothing), topk=int(config.train.topk))
  stats = jax.jit(lambda p, b: bc.eval_step(p, b, **kw))(params, batch)
  m = jax.device_get(bc.stats_to_metrics(stats))
  return {"loss": float(m["loss"]), "accuracy": float(m["accuracy"]), "num_tokens": int(m["num_tokens"])}


LABELS = {"log_replay": "Log replay", "tokenized_log": "Tokenized log", "stand_still": "Stand-still",
          "constant_velocity": "Constant velocity"}
ROWS = (("realism_meta_metric", "Metametric"), ("min_ade", "minADE (m)"), ("simulated_collision_rate", "collision rate"),
        ("simulated_offroad_rate", "offroad rate"), ("kinematic_metrics", "kinematic"),
        ("interactive_metrics", "interactive"), ("map_based_metrics", "map-based"))


def read_evals(folder: str) -> dict:
  """{"steps": {step: evaluation}, "baselines": {kind: evaluation}} of a bin/eval_policy folder."""
  from decompgail_jax.errors import UserError
  if not os.path.isdir(folder):
    raise FileNotFoundError(f"{folder}: not a bin/eval_policy output folder")
  out = {"steps": {}, "baselines": {}}
  for name in sorted(os.listdir(folder)):
    if not name.endswith(".json"):
      continue
    with open(os.path.join(folder, name)) as f:
      res = json.load(f)
    if name.startswith("step_"):
      out["steps"][int(name[5:-5])] = res
    elif name.startswith("baseline_"):
      out["baselines"][name[9:-5]] = res
  if not out["steps"]:
    raise UserError(f"{folder}: no step_<N>.json (bin/eval_policy --out {folder})")
  return out


def _scenes(evals: dict) -> list[str]:
  for res in list(evals["steps"].values()) + list(evals["baselines"].values()):
    return list(res.get("demo", {}).get("scenario_ids", []))
  return []


def _table(rows: list[tuple[str, dict]]) -> str:
  head = "| run | " + " | ".join(label for _, label in ROWS) + " |"
  sep = "|---|" + "---:|" * len(ROWS)
  body = ["| " + name + " | " + " | ".join(f"{b[k]:.4f}" for k, _ in ROWS) + " |" for name, b in rows]
  return "\n".join([head, sep] + body)


def model_card(card: dict, evals: dict, curve: dict, records: list[dict]) -> str:
  """MODEL_CARD.md from the card, the shipped step's evaluation (with baselines) and the curve."""
  step = card["step"]
  n_scenes = len(_scenes(evals))
  ev = evals["steps"][step]["demo"]
  rows = [(LABELS[k], v["buckets"]) for k, v in sorted(evals["baselines"].items(), key=lambda kv: list(LABELS).index(kv[0]))]
  rows.append((f"**{card['name']}** (update {step})", evals["steps"][step]["buckets"]))
  crow = [(f"update {s}", v["buckets"]) for s, v in sorted(curve["steps"].items())]
  vals = [r for r in records if "val_loss" in r]
  m = card["model"]
  lines = [
      f"# {card['name']}", "",
      f"SMART-{m['name']} ({card['params']:,} parameters) BC-pretrained on the synthetic WOMD world "
      "(teacher forcing, label smoothing 0.1). Restore it by name: `checkpointing.restore_params"
      f"(\"{card['name']}\")`, `bin/rollout --checkpoint {card['name']}`, `bin/train_gail --init {card['name']}`.", "",
      "| field | value |", "|---|---|",
      f"| update | {step} |", f"| vocabulary | `{card['vocab_path']}`, hash `{card['vocab_hash']}` |",
      f"| code commit | `{card['commit'] or 'unknown'}` |", f"| command | `{card['command']}` |",
      f"| training time | {card['train_seconds'] / 60:.0f} min on 2 CPU cores |" if card.get("train_seconds") else
      "| training time | not recorded |",
      f"| model | hidden {m['hidden_dim']}, {m['num_heads']}x{m['head_dim']} heads, {m['num_map_layers']} map / "
      f"{m['num_agent_layers']} agent layers, radii {m['pl2pl_radius']:g} / {m['pl2a_radius']:g} / {m['a2a_radius']:g} m, "
      f"K {m['k_map_map']} / {m['k_map_agent']} / {m['k_agent_agent']} |",
      f"| validation loss / accuracy | {card['val_metrics'].get('val_loss', float('nan')):.4f} / "
      f"{card['val_metrics'].get('val_accuracy', float('nan')):.4f} |" if card.get("val_metrics") else "| validation | none |",
      f"| check batch (tests/test_pretrained.py) | loss {card['check_batch']['loss']:.6f} on synthetic val scenes "
      f"{card['check_batch']['indices']} (seed {card['check_batch']['seed']}) |", "",
      f"## Closed loop: {n_scenes} validation scenes x {ev['num_rollouts']} rollouts (JAX WOSAC 2025; "
      f"sampler top-{ev['top_k']}, temperature {ev['temperature']:g}, seed {ev['seed']})", "",
      _table(rows), "", "`eval.json` holds these evaluations in full.", "",
  ]
  if crow:
    lines += [f"## Learning curve ({len(_scenes(curve))} validation scenes per point)", "",
              "![learning curve](learning_curve.png)", "", _table(crow), ""]
  if vals:
    lines += ["Validation (teacher forcing): " + ", ".join(f"update {r['step']}: loss {r['val_loss']:.3f}, accuracy "
                                                             f"{r['val_accuracy']:.3f}" for r in vals), ""]
  return "\n".join(lines)


def _commit() -> str:
  try:
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return ""


def main(argv) -> int:
  p = make_parser("ship_policy", __doc__.splitlines()[0])
  p.add_argument("--workdir", required=True, help="the bin/train_bc workdir")
  p.add_argument("--step", default="best", help="best (default), latest or an integer")
  p.add_argument("--name", required=True, help="the shipped name (decompgail_jax.pretrained.NAMES)")
  p.add_argument("--eval", required=True, help="bin/eval_policy folder with the shipped step's JSON (and baselines)")
  p.add_argument("--curve", default=None, help="bin/eval_policy folder of several steps (the learning curve)")
  p.add_argument("--command", default="", help="the training command, for the card")
  p.add_argument("--train-seconds", type=float, default=None, help="wall time of the training, for the card")
  p.add_argument("--commit", default=None, help="the code commit the training ran (default: the checkout's HEAD)")
  p.add_argument("--notes", default=None, help="a markdown file appended to MODEL_CARD.md (the recipe's story)")
  a = p.parse_args(argv)
  import ml_collections

  from decompgail_jax import pretrained
  from decompgail_jax.errors import UserError
  from decompgail_jax.train import checkpointing
  from decompgail_jax.train.smart_task import load_vocabulary

  if a.name not in pretrained.NAMES:
    raise UserError(f"--name {a.name!r}: add it to decompgail_jax.pretrained.NAMES first")
  workdir, step = checkpointing.resolve_step(a.workdir, int(a.step) if a.step.isdigit() else a.step)
  config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(workdir, step))
  vocab = load_vocabulary(config.tokens)
  params = checkpointing.restore_params(workdir, step, vocab_hash=vocab.content_hash)
  packaged = pretrained.asset_path(os.path.basename(config.tokens.vocab_path))
  if os.path.isfile(packaged) and os.path.samefile(packaged, pretrained.resolve_file(config.tokens.vocab_path)):
    config.tokens.vocab_path = pretrained.PACKAGE_PREFIX + os.path.basename(packaged)
  meta = checkpointing.Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    metrics = meta.read_meta(step).get("metrics")
  finally:
    meta.close()
  out = pretrained.asset_path(a.name)
  tmp = out + f".tmp-{os.getpid()}"
  shutil.rmtree(tmp, ignore_errors=True)
  ckpt = checkpointing.Checkpointer(tmp, config=config, vocab_hash=vocab.content_hash, keep=1, keep_best=0,
                                    async_save=False)
  ckpt.save(step, {"params": params}, metrics=metrics)
  ckpt.close()
  card = {"name": a.name, "step": int(step), "vocab_hash": vocab.content_hash, "vocab_path": config.tokens.vocab_path,
          "commit": a.commit or _commit(), "command": a.command, "train_seconds": a.train_seconds,
          "params": checkpointing.count_params(params), "model": config.model.to_dict(),
          "val_metrics": metrics, "check_batch": {**CHECK_SCENES, **check_loss(config, params)}}
  with open(os.path.join(tmp, "card.json"), "w") as f:
    json.dump(card, f, indent=1, sort_keys=True)
  evals = read_evals(a.eval)
  if step not in evals["steps"]:
    raise UserError(f"{a.eval}: no step_{step}.json (run bin/eval_policy --steps {step} --out {a.eval})")
  with open(os.path.join(tmp, "eval.json"), "w") as f:
    json.dump({"step": evals["steps"][step], "baselines": evals["baselines"]}, f, indent=1, sort_keys=True)
  curve = read_evals(a.curve) if a.curve else {"steps": {}, "baselines": {}}
  from decompgail_jax.viz.figures import read_jsonl
  from decompgail_jax.viz.learning_curve import learning_curve_figure
  records = read_jsonl(os.path.join(workdir, "metrics.jsonl"))
  buckets = lambda d: {k: v["buckets"] for k, v in d.items()}
  learning_curve_figure(records, buckets(curve["steps"]), os.path.join(tmp, "learning_curve.png"),
                        baselines={LABELS[k]: v for k, v in buckets(curve["baselines"]).items()})
  with open(os.path.join(tmp, "learning_curve.json"), "w") as f:
    json.dump({"log": records, "closed_loop": buckets(curve["steps"]), "baselines": buckets(curve["baselines"]),
               "scenes": _scenes(curve)}, f, indent=1, sort_keys=True)
  with open(os.path.join(tmp, "MODEL_CARD.md"), "w") as f:
    f.write(model_card(card, evals, curve, records))
    if a.notes:
      with open(a.notes) as notes:
        f.write("\n\n" + notes.read().strip() + "\n")
  shutil.rmtree(out, ignore_errors=True)
  os.replace(tmp, out)
  print(f"shipped {workdir} step {step} -> {out} (check-batch loss {card['check_batch']['loss']:.6f})")
  return 0


if __name__ == "__main__":
  run(main)
