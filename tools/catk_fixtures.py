#!/usr/bin/env python
"""Makes tests/fixtures/catk/catk_parity.npz: CAT-K's preprocessed and tokenized tensors of one
synthetic scenario of ours, the reference that tests/test_catk_parity.py compares our pipeline with.

CAT-K (NVlabs/catk, non-commercial licence) is imported from a checkout given with --catk and never
copied into this repository; only the numbers it computes are written. Run it with an oracle
virtualenv that has CAT-K's dependencies (tests/fixtures/catk/README.md lists the versions used):

  /tmp/hcatk_venv/bin/python tools/catk_fixtures.py --catk /path/to/catk --out tests/fixtures/catk

Steps: generate the scenario with our generator (deterministic in its arguments) and write it as a
one-record TFRecord in a temporary folder; run CAT-K's `src/data_preprocess.py` on it (`wm2argo`, the
validation-split path: no 150 m masking, no train mask); tokenize the result with CAT-K's
`TokenProcessor` in eval mode twice, once with CAT-K's own agent vocabulary and once with ours
(decompgail_jax/assets/vocab_synthetic.npz written in CAT-K's token-file layout), so the tokens can
be compared without CAT-K's token file.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import importlib.util
import json
import pickle
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# seed 3, index 6, 40 tracks, 2 tiles: lanes with stop signs and signals, crosswalks and driveways
# (CAT-K mixes them in proto order), vehicles, pedestrians, a cyclist, OTHER tracks, an agent first
# seen at step 3 (back-extrapolated) and occlusion gaps (interpolated).
SCENARIO = {"seed": 3, "index": 6, "split": "train", "max_tracks": 40, "tiles": 2}
OUR_VOCAB = REPO / "decompgail_jax" / "assets" / "vocab_synthetic.npz"
TYPE_NAMES = ("veh", "ped", "cyc")
PACKAGES = ("torch", "torch_geometric", "numpy", "scipy", "pandas", "tensorflow-cpu", "protobuf",
            "waymo-open-dataset-tf-2-12-0", "omegaconf")


def our_vocab_token_all(path: Path) -> dict:
  """Our vocabulary as CAT-K's `token_all`: {type: f32 [V, 6, 4, 2]} canonical boxes at each pose,
  corners front-left, front-right, rear-right, rear-left (the order both codes use)."""
  with np.load(path) as z:
    traj, size = z["traj"].astype(np.float32), z["box_size"].astype(np.float32)
  out = {}
  for k, name in enumerate(TYPE_NAMES):
    x, y, h = traj[k, ..., 0], traj[k, ..., 1], traj[k, ..., 2]
    lx = np.array([0.5, 0.5, -0.5, -0.5], np.float32) * size[k, 0]
    ly = np.array([0.5, -0.5, -0.5, 0.5], np.float32) * size[k, 1]
    c, s = np.cos(h)[..., None], np.sin(h)[..., None]
    out[name] = np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], -1).astype(np.float32)
  return out


def catk_preprocess(catk: Path, record: Path, work: Path) -> dict:
  """CAT-K's cached scenario dict (`wm2argo` output) of the one-record TFRecord `record`."""
  from src.data_preprocess import wm2argo
  wm2argo(record.as_posix(), split="validation", output_dir=work, output_dir_tfrecords_splitted=None)
  (pkl,) = work.glob("*.pkl")
  with open(pkl, "rb") as f:
    return pickle.load(f)


def catk_tokenize(raw: dict, agent_token_file: str, map_token_file: str = "map_traj_token5.pkl"):
  """(tokenized map, tokenized agent, the batch after tokenization) from CAT-K's TokenProcessor in eval mode.
  Token files are names in CAT-K's src/smart/tokens/ or absolute paths."""
  from omegaconf import DictConfig
  from torch_geometric.data import Batch
  from src.smart.datamodules.target_builder import WaymoTargetBuilderVal
  from src.smart.tokens.token_processor import TokenProcessor

  batch = Batch.from_data_list([WaymoTargetBuilderVal()(copy.deepcopy(raw))])
  off = DictConfig({"num_k": 1, "temp": 1.0})
  tp = TokenProcessor(map_token_file=map_token_file, agent_token_file=agent_token_file,
                      map_token_sampling=off, agent_token_sampling=off).eval()
  tok_map, tok_agent = tp(batch)
  return tok_map, tok_agent, batch


def write_map_templates(path: Path) -> None:
  """Our arc templates (`tokens.map_templates.arc_templates`) as a CAT-K map token file."""
  from decompgail_jax.tokens.map_templates import SAMPLE_POINTS, arc_templates
  t = arc_templates().astype(np.float64)
  with open(path, "wb") as f:
    pickle.dump({"traj_src": t, "sample_pt": t[:, list(SAMPLE_POINTS)]}, f)


def _np(t) -> np.ndarray:
  return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def agent_token_arrays(prefix: str, tok_agent: dict, batch) -> dict:
  """The vocabulary-dependent chain ([N, 18]) plus the tokenizer's cleaned / extrapolated 10 Hz inputs."""
  out = {f"{prefix}_{k}": _np(tok_agent[k]) for k in ("valid_mask", "gt_idx", "gt_pos", "gt_heading",
                                                     "gt_pos_raw", "gt_head_raw", "gt_valid_raw")}
  # TokenProcessor mutates validity, heading and velocity of the batch in place (positions only in a copy).
  for k in ("valid_mask", "heading", "velocity"):
    out[f"{prefix}_10hz_{k}"] = _np(batch["agent"][k])
  return out


def random_state_dict(shapes: dict, seed: int) -> dict:
  """A random state dict from numpy alone, so a later test can rebuild it without torch or a stored copy.

  Tensor i of the sorted names draws from default_rng([seed, i]): 2-D and larger ~ U(-b, b) with
  b = sqrt(6 / (shape[0] + shape[1])) (Xavier-like); 1-D tensors named *norm*.weight ~ 1 + 0.2 N(0, 1);
  every other 1-D tensor (biases, LayerNorm shifts) ~ 0.1 N(0, 1). CAT-K's own initialisation has every
  LayerNorm at 1 / 0 and every bias at 0, which would hide a swapped LayerNorm or a dropped bias.
  A self-attention layer's attn_prenorm_x_src is one module with its attn_prenorm_x_dst in CAT-K
  (stored under both names), so it takes x_dst's draw, as a real checkpoint has them equal.
  """
  out = {}
  for i, name in enumerate(sorted(shapes)):
    shape = tuple(shapes[name])
    rng = np.random.default_rng([seed, i])
    if len(shape) >= 2:
      b = np.sqrt(6.0 / (shape[0] + shape[1]))
      v = rng.uniform(-b, b, shape)
    elif "norm" in name and name.endswith(".weight"):
      v = 1.0 + 0.2 * rng.standard_normal(shape)
    else:
      v = 0.1 * rng.standard_normal(shape)
    out[name] = v.astype(np.float32)
  for name in out:
    twin = name.replace("attn_prenorm_x_src", "attn_prenorm_x_dst")
    if twin != name and "pt2a_attn_layers" not in name:
      out[name] = out[twin]
  return out


MODEL_SEED = 0
LOGIT_COLUMNS = np.arange(0, 2048, 32)  # 64 of the 2048 logits per (agent, step), to keep the fixture small
MAP_ROWS_EVERY = 8  # every 8th map piece's encoder feature
AGENTS_EVERY = 4  # every 4th agent's intermediate features


def _brute_force_torch_cluster():
  """A stand-in `torch_cluster` module (radius, radius_graph with its output layout) for an oracle venv
  where the compiled package is missing (its source build takes over an hour on 2 shared cores).
  It raises where a neighbour cap would bind, so its edge sets are torch_cluster's; only the edge order,
  and so the float summation order, can differ."""
  import types
  import torch

  def radius(x, y, r, batch_x=None, batch_y=None, max_num_neighbors=32, num_workers=1, batch_size=None):
    bx = torch.zeros(x.shape[0], dtype=torch.long) if batch_x is None else batch_x
    by = torch.zeros(y.shape[0], dtype=torch.long) if batch_y is None else batch_y
    ok = (((y[:, None].double() - x[None].double()) ** 2).sum(-1) <= float(r) ** 2) & (by[:, None] == bx[None])
    if ok.numel() and int(ok.sum(1).max()) > max_num_neighbors:
      raise RuntimeError(f"{int(ok.sum(1).max())} neighbours exceed max_num_neighbors={max_num_neighbors}")
    iy, ix = torch.nonzero(ok, as_tuple=True)
    return torch.stack([iy, ix], 0)  # row 0 indexes y (the queries), row 1 x

  def radius_graph(x, r, batch=None, loop=False, max_num_neighbors=32, flow="source_to_target", num_workers=1,
                   batch_size=None):
    e = radius(x, x, r, batch, batch, max_num_neighbors if loop else max_num_neighbors + 1)
    row, col = (e[1], e[0]) if flow == "source_to_target" else (e[0], e[1])
    keep = torch.ones_like(row, dtype=torch.bool) if loop else row != col
    return torch.stack([row[keep], col[keep]], 0)

  mod = types.ModuleType("torch_cluster")
  mod.radius, mod.radius_graph = radius, radius_graph
  return mod


def model_arrays(catk: Path, raw: dict, agent_token_file: str, map_token_file: str) -> dict:
  """CAT-K SMART-nano with `random_state_dict` weights on the scene (eval mode: no dropout, no history
  drop), with our arc map templates: its exact inputs (`model_in_*`), the map-encoder features after
  each stage (every 8th piece), the agent node embeddings and block-0 outputs (every 4th agent), the
  teacher-forced logits, and one closed-loop rollout (`inference`) with its per-step logits. OTHER tracks (CAT-K type 3, which its 3-row type embedding cannot index)
  enter as vehicles, as ours do."""
  import torch
  from omegaconf import OmegaConf
  if importlib.util.find_spec("torch_cluster") is not None:
    cluster = metadata.version("torch_cluster")
  else:
    sys.modules["torch_cluster"] = _brute_force_torch_cluster()
    cluster = "brute-force stand-in (tools/catk_fixtures.py)"
  from src.smart.modules.smart_decoder import SMARTDecoder

  base = OmegaConf.load(catk / "configs" / "model" / "smart.yaml").model_config.decoder
  nano = OmegaConf.load(catk / "configs" / "model" / "smart_nano_1M.yaml").model_config.decoder
  cfg = OmegaConf.to_container(OmegaConf.merge(base, nano), resolve=True)
  raw = copy.deepcopy(raw)
  t = raw["agent"]["type"]
  raw["agent"]["type"] = torch.where(t > 2, torch.zeros_like(t), t)
  tok_map, tok_agent, _ = catk_tokenize(raw, agent_token_file, map_token_file)
  enc = SMARTDecoder(**cfg, n_token_agent=2048).eval()
  shapes = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
  sd = random_state_dict(shapes, MODEL_SEED)
  enc.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()}, strict=True)
  loaded = {k: _np(v) for k, v in enc.state_dict().items()}
  assert all(np.array_equal(loaded[k], sd[k]) for k in sd), "state dict did not load as drawn"

  seen = {}
  def keep(name):
    return lambda mod, args, out: seen.__setitem__(name, _np(out))
  hooks = [enc.map_encoder.pt2pt_layers[0].register_forward_pre_hook(
      lambda mod, args: seen.__setitem__("map_in", _np(args[0])))]
  hooks += [enc.map_encoder.pt2pt_layers[i].register_forward_hook(keep(f"map_{i}"))
            for i in range(len(enc.map_encoder.pt2pt_layers))]
  dec = enc.agent_encoder
  hooks += [dec.fusion_emb.register_forward_hook(keep("agent_emb")),
            dec.t_attn_layers[0].register_forward_hook(keep("agent_t0")),
            dec.pt2a_attn_layers[0].register_forward_hook(keep("agent_m0")),
            dec.a2a_attn_layers[0].register_forward_hook(keep("agent_a0"))]
  torch.manual_seed(0)
  with torch.no_grad():
    map_feature = enc.map_encoder(tok_map)
    pred = enc.agent_encoder(tok_agent, map_feature)
  for h in hooks:
    h.remove()
  # One closed-loop rollout: each agent takes the token nearest its logged next box among all 2048
  # (CAT-K's CLSFT selection with k = V, temperature 1e-5), so the chain follows the log and does not
  # hinge on near-tied random-weight logits; the per-step logits are what the test replays.
  from omegaconf import DictConfig
  torch.manual_seed(0)
  with torch.no_grad():
    roll = enc.inference(tok_map, tok_agent, DictConfig({"criterium": "topk_prob_sampled_with_dist",
                                                         "num_k": 2048, "temp": 1e-5}))
  roll_logits = _np(roll["next_token_logits"])  # [N, 16, 2048]
  logits = _np(pred["next_token_logits"])  # [N, 16, 2048]
  n_agent, n_step = tok_agent["sampled_idx"].shape
  rows = np.arange(0, map_feature["pt_token"].shape[0], MAP_ROWS_EVERY)
  agents = np.arange(0, n_agent, AGENTS_EVERY)
  step_major = lambda a: a.reshape(n_step, n_agent, -1).transpose(1, 0, 2)  # CAT-K's [n_step * n_agent, H]
  stages = {"model_map_in": seen["map_in"][rows]}
  stages.update({f"model_map_layer{i}": seen[f"map_{i}"][rows] for i in range(len(enc.map_encoder.pt2pt_layers))})
  stages.update({"model_agent_emb": seen["agent_emb"].reshape(n_agent, n_step, -1)[agents],
                 "model_agent_t0": seen["agent_t0"].reshape(n_agent, n_step, -1)[agents],
                 "model_agent_m0": step_major(seen["agent_m0"])[agents],
                 "model_agent_a0": step_major(seen["agent_a0"])[agents]})
  pos = _np(tok_map["position"]).astype(np.float64)
  near = (np.linalg.norm(pos[:, None] - pos[None], axis=-1) < cfg["pl2pl_radius"]).sum(1) - 1
  if near.max() > 100:  # torch_cluster's max_num_neighbors=100 would then pick an arbitrary subset
    print(f"warning: a map piece has {near.max()} neighbours within {cfg['pl2pl_radius']} m (cap 100)")
  inputs = {f"model_in_map_{k}": _np(tok_map[k]) for k in ("position", "orientation", "token_idx", "type", "pl_type",
                                                            "light_type")}
  inputs.update({f"model_in_agent_{k}": _np(tok_agent[k]) for k in ("sampled_idx", "sampled_pos", "sampled_heading",
                                                                    "valid_mask", "type", "shape")})
  return {"model_config": np.str_(json.dumps(cfg, sort_keys=True)), "model_seed": np.int64(MODEL_SEED),
          "model_torch_cluster": np.str_(cluster),
          "model_param_names": np.array(sorted(shapes)),
          "model_param_shapes": np.str_(json.dumps({k: list(v) for k, v in shapes.items()}, sort_keys=True)),
          **inputs, **stages, "model_agent_rows": agents,
          "model_map_rows": rows, "model_map_max_neighbours": np.int64(near.max()),
          "model_map_feature": _np(map_feature["pt_token"])[rows],
          "model_logit_columns": LOGIT_COLUMNS, "model_logits": logits[..., LOGIT_COLUMNS],
          "model_logits_argmax": logits.argmax(-1), "model_logits_logsumexp": _logsumexp(logits),
          "model_logits_valid": _np(pred["next_token_valid"]),
          "model_roll_idx": _np(roll["pred_idx"]), "model_roll_pos": _np(roll["pred_pos"]),
          "model_roll_head": _np(roll["pred_head"]), "model_roll_valid": _np(roll["pred_valid"]),
          "model_roll_logits": roll_logits[..., LOGIT_COLUMNS], "model_roll_logsumexp": _logsumexp(roll_logits)}


def _logsumexp(x: np.ndarray) -> np.ndarray:
  x = x.astype(np.float64)
  m = x.max(-1, keepdims=True)
  return (m[..., 0] + np.log(np.exp(x - m).sum(-1))).astype(np.float32)


def versions() -> dict:
  out = {"python": sys.version.split()[0]}
  for p in PACKAGES:
    try:
      out[p] = metadata.version(p)
    except metadata.PackageNotFoundError:
      pass
  return out


def catk_commit(catk: Path, given: str | None) -> str:
  if given:
    return given
  try:
    return subprocess.run(["git", "-C", str(catk), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--catk", required=True, type=Path, help="a CAT-K checkout (the folder holding src/)")
  p.add_argument("--out", required=True, type=Path, help="output folder (tests/fixtures/catk)")
  p.add_argument("--catk-commit", default=None, help="CAT-K commit, when --catk is not a git checkout")
  p.add_argument("--no-model", action="store_true", help="skip the SMART-nano outputs")
  args = p.parse_args(argv)
  catk = args.catk.resolve()
  sys.path[:0] = [str(REPO), str(catk)]
  from decompgail_jax.data import tfrecord
  from decompgail_jax.data.synthetic import generate

  data = generate.generate_scenario(SCENARIO["seed"], SCENARIO["index"], SCENARIO["split"],
                                    max_tracks=SCENARIO["max_tracks"], tiles=SCENARIO["tiles"])
  out = {"scenario_params": np.str_(json.dumps(SCENARIO, sort_keys=True)),
         "scenario_sha256": np.str_(hashlib.sha256(data).hexdigest()),
         "catk_commit": np.str_(catk_commit(catk, args.catk_commit)),
         "versions": np.str_(json.dumps(versions(), sort_keys=True))}
  with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    record = tmp / "scenario.tfrecord"
    tfrecord.write_tfrecord(record, [data])
    raw = catk_preprocess(catk, record, tmp)
    vocab_pkl = tmp / "our_vocab.pkl"
    with open(vocab_pkl, "wb") as f:
      pickle.dump({"token_all": our_vocab_token_all(OUR_VOCAB)}, f)
    tok_map, tok_catk, batch_catk = catk_tokenize(raw, "agent_vocab_555_s2.pkl")
    _, tok_ours, batch_ours = catk_tokenize(raw, str(vocab_pkl))
    templates_pkl = tmp / "arc_map_templates.pkl"
    write_map_templates(templates_pkl)
    if not args.no_model:
      out.update(model_arrays(catk, raw, str(vocab_pkl), str(templates_pkl)))

  out["scenario_id"] = np.str_(raw["scenario_id"])
  for k in ("valid_mask", "role", "id", "type", "position", "heading", "velocity", "shape"):
    out[f"agent_{k}"] = _np(raw["agent"][k])
  out["map_traj_pos"] = _np(raw["map_save"]["traj_pos"])
  out["map_traj_theta"] = _np(raw["map_save"]["traj_theta"])
  for k in ("type", "pl_type", "light_type"):
    out[f"map_{k}"] = _np(raw["pt_token"][k])
  out["map_token_idx"] = _np(tok_map["token_idx"])  # CAT-K's 1024-template index (for model parity)
  out.update(agent_token_arrays("tok_ours", tok_ours, batch_ours))
  out.update(agent_token_arrays("tok_catk", tok_catk, batch_catk))
  out["tok_catk_gt_z_raw"] = _np(tok_catk["gt_z_raw"])

  args.out.mkdir(parents=True, exist_ok=True)
  path = args.out / "catk_parity.npz"
  np.savez_compressed(path, **out)
  print(f"{path}: {path.stat().st_size} bytes, {len(out)} arrays, scenario {raw['scenario_id']}, "
        f"{int(raw['agent']['num_nodes'])} agents, {int(raw['pt_token']['num_nodes'])} map pieces")
  return 0


if __name__ == "__main__":
  sys.exit(main())
