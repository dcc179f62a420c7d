#!/usr/bin/env python
"""CAT-K's own timings on one synthetic scenario of ours: the peer half of `bin/benchmark catk_peer`.

Run with the CAT-K oracle virtualenv (tests/fixtures/catk/README.md lists the packages), never the
project's; CAT-K (non-commercial licence) is imported from --catk and nothing of it is copied:

  /tmp/hcatk_venv/bin/python tools/catk_peer.py --catk CATK --preset tiny --scenario '{"seed": 0, ...}'

The scenario is made by our generator from the JSON arguments (as the benchmark makes it on its side),
preprocessed by CAT-K's `wm2argo` and tokenized by its `TokenProcessor` (eval mode), with CAT-K's own
agent and map token files. CAT-K's SMARTDecoder (its own initialisation) is then timed on it: R
sequential `inference` calls (each a full 16-step rollout, the map encoded each time, as CAT-K's
validation does; top-5 sampling) and S training steps (train-mode forward, label-smoothed cross
entropy on the next-token targets, backward, AdamW; the tokenizer is not in the timed step). Prints
one JSON line.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--catk", required=True, type=Path)
  p.add_argument("--preset", default="tiny", choices=("nano", "mini", "tiny"))
  p.add_argument("--scenario", required=True, help="generate_scenario arguments as JSON (seed, index, split, max_tracks, tiles)")
  p.add_argument("--rollouts", type=int, default=32)
  p.add_argument("--train-steps", type=int, default=3)
  p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
  a = p.parse_args(argv)
  catk = a.catk.resolve()
  sys.path[:0] = [str(REPO), str(catk), str(HERE)]
  import catk_fixtures as cf
  import torch
  from omegaconf import DictConfig, OmegaConf

  if a.threads:
    torch.set_num_threads(a.threads)
  if importlib.util.find_spec("torch_cluster") is not None:
    cluster = metadata.version("torch_cluster")
  else:
    sys.modules["torch_cluster"] = cf._brute_force_torch_cluster()
    cluster = "brute-force stand-in (tools/catk_fixtures.py)"
  from src.smart.modules.smart_decoder import SMARTDecoder

  from decompgail_jax.data import tfrecord
  from decompgail_jax.data.synthetic import generate

  sc = json.loads(a.scenario)
  data = generate.generate_scenario(sc["seed"], sc["index"], sc.get("split", "val"), max_tracks=sc["max_tracks"],
                                    tiles=sc["tiles"])
  with tempfile.TemporaryDirectory() as tmp:
    record = Path(tmp) / "scenario.tfrecord"
    tfrecord.write_tfrecord(record, [data])
    raw = cf.catk_preprocess(catk, record, Path(tmp))
  t = raw["agent"]["type"]
  raw["agent"]["type"] = torch.where(t > 2, torch.zeros_like(t), t)  # OTHER as vehicles, as ours
  tok_map, tok_agent, _ = cf.catk_tokenize(raw, "agent_vocab_555_s2.pkl")
  base = OmegaConf.load(catk / "configs" / "model" / "smart.yaml").model_config.decoder
  if a.preset != "tiny":
    name = {"nano": "smart_nano_1M.yaml", "mini": "smart_mini_3M.yaml"}[a.preset]
    base = OmegaConf.merge(base, OmegaConf.load(catk / "configs" / "model" / name).model_config.decoder)
  cfg = OmegaConf.to_container(base, resolve=True)
  torch.manual_seed(0)
  enc = SMARTDecoder(**cfg, n_token_agent=2048)
  sampling = DictConfig({"criterium": "topk_prob", "num_k": 5, "temp": 1.0})

  enc.eval()
  with torch.no_grad():
    enc.inference(tok_map, tok_agent, sampling)  # warm-up
    t0 = time.perf_counter()
    for _ in range(a.rollouts):
      enc.inference(tok_map, tok_agent, sampling)
    rollout_s = time.perf_counter() - t0

  enc.train()
  opt = torch.optim.AdamW(enc.parameters(), lr=5e-4, weight_decay=0.01)
  target = tok_agent["gt_idx"][:, 2:]  # position k predicts token k + 1 (positions 1 .. 16)

  def step():
    out = enc(tok_map, tok_agent)
    logits, valid = out["next_token_logits"], out["next_token_valid"]
    loss = torch.nn.functional.cross_entropy(logits[valid], target[valid], label_smoothing=0.1)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(enc.parameters(), 0.5)
    opt.step()
    return float(loss)

  step()  # warm-up
  t0 = time.perf_counter()
  for _ in range(a.train_steps):
    step()
  step_s = (time.perf_counter() - t0) / a.train_steps
  print(json.dumps({"preset": a.preset, "agents": int(raw["agent"]["num_nodes"]),
                    "map_tokens": int(raw["pt_token"]["num_nodes"]), "rollouts": a.rollouts,
                    "rollouts_s": rollout_s, "train_step_s": step_s, "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "torch_cluster": cluster}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
