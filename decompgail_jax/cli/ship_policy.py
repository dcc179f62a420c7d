"""bin/ship_policy: a BC workdir's checkpoint -> a params-only policy shipped in the package.

  bin/ship_policy --workdir runs/bc_shipped --step best --name bc_nano_synthetic \\
                  --eval runs/bc_shipped/closed_loop/step_2000.json --command "bin/train_bc ..."

Writes `decompgail_jax/assets/<name>/`: `checkpoints/<step>/` (Orbax: state = {"params"}, the
run's config with the vocabulary named as the packaged file, meta with its hash), `eval.json`
(the closed-loop evaluation given) and `card.json` (vocabulary hash, code commit, command,
training time, parameter count, and the loss on a fixed validation batch that
tests/test_pretrained.py recomputes). MODEL_CARD.md is written by hand from these.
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
  p.add_argument("--eval", default=None, help="its closed-loop evaluation JSON (bin/eval_policy)")
  p.add_argument("--command", default="", help="the training command, for the card")
  p.add_argument("--train-seconds", type=float, default=None, help="wall time of the training, for the card")
  a = p.parse_args(argv)
  import ml_collections

  from decompgail_jax import pretrained
  from decompgail_jax.errors import UserError
  from decompgail_jax.train import checkpointing
  from decompgail_jax.train.smart_task import load_vocabulary

  if a.name not in pretrained.NAMES:
    raise UserError(f"--name {a.name!r}: add it to decompgail_jax.pretrained.NAMES first")
  workdir, step = checkpointing._resolve(a.workdir, int(a.step) if a.step.isdigit() else a.step)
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
          "commit": _commit(), "command": a.command, "train_seconds": a.train_seconds,
          "params": checkpointing.count_params(params), "model": config.model.to_dict(),
          "val_metrics": metrics, "check_batch": {**CHECK_SCENES, **check_loss(config, params)}}
  with open(os.path.join(tmp, "card.json"), "w") as f:
    json.dump(card, f, indent=1, sort_keys=True)
  if a.eval:
    shutil.copyfile(a.eval, os.path.join(tmp, "eval.json"))
  keep = [n for n in ("MODEL_CARD.md", "learning_curve.png", "learning_curve.json") if os.path.isfile(os.path.join(out, n))]
  for n in keep:
    shutil.copyfile(os.path.join(out, n), os.path.join(tmp, n))
  shutil.rmtree(out, ignore_errors=True)
  os.replace(tmp, out)
  print(f"shipped {workdir} step {step} -> {out} (check-batch loss {card['check_batch']['loss']:.6f})")
  return 0


if __name__ == "__main__":
  run(main)
