"""bin/import_catk: a CAT-K SMART checkpoint -> an Orbax workdir that our commands take as their own.

  bin/import_catk --checkpoint epoch_63.ckpt --catk-python CATK_VENV/bin/python --catk-tokens CATK/src/smart/tokens --workdir runs/catk_bc

--checkpoint: CAT-K's Lightning `.ckpt` (SMART nano / mini / tiny, BC or CLSFT), read by CAT-K's own
environment (--catk-python CATK_VENV/bin/python runs tools/catk_ckpt_to_npz.py there: this one has no
torch), or the `.npz` that tool writes (tensor names as keys, the decoder config as JSON under
"__decoder_config__"). --catk-tokens: the folder with CAT-K's token files (read at
run time, never copied into this repository): the agent vocabulary named by the checkpoint's config
(else --agent-tokens) and the map templates (--map-tokens). Writes WORKDIR/vocab_catk.npz (agent
tokens and map templates, our format) and WORKDIR/checkpoints/STEP (state {"params"}, the run config:
--config with the model section CAT-K's, `model.map_tokens = "templates"`, `model.motion_feature =
"catk"`). `bin/rollout`, `bin/evaluate` and `bin/export_submission` take it; `bin/train_gail` and `bin/train_clsft`
with `--init WORKDIR --model-from-init` (the architecture and vocabulary from it).
"""
from __future__ import annotations

import dataclasses
import json
import os

from decompgail_jax.cli.common import make_parser, run

DEFAULT_CONFIG = "configs/bc_tiny_womd.py"
AGENT_TOKENS = "agent_vocab_555_s2.pkl"
MAP_TOKENS = "map_traj_token5.pkl"
VOCAB_FILE = "vocab_catk.npz"
DECODER_KEY = "__decoder_config__"


# CAT-K's environment converts a Lightning .ckpt (torch, omegaconf); the project's never imports torch.
CKPT_TOOL = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "tools",
                         "catk_ckpt_to_npz.py")


def ckpt_to_npz(path: str, catk_python: str | None, out: str) -> None:
  """Converts a Lightning .ckpt with `catk_python` (CAT-K's interpreter) running CKPT_TOOL."""
  import subprocess

  from decompgail_jax.errors import UserError
  if not catk_python:
    raise UserError(f"{path}: a CAT-K Lightning checkpoint is read by CAT-K's own environment (torch): pass "
                    f"--catk-python CATK_VENV/bin/python, or convert it there with {CKPT_TOOL} CKPT OUT.npz")
  try:
    r = subprocess.run([catk_python, CKPT_TOOL, path, out], capture_output=True, text=True)
  except OSError as e:
    raise UserError(f"--catk-python {catk_python}: cannot run it ({e.strerror})") from None
  if r.returncode:
    last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
    raise UserError(f"{path}: {os.path.basename(CKPT_TOOL)} under {catk_python} failed: {last}")


def read_catk_checkpoint(path: str, catk_python: str | None = None) -> tuple[dict, dict, str | None, int]:
  """(state dict {name: np.ndarray}, decoder config, agent token file named by it or None, step) of an
  .npz state dict, or of a Lightning .ckpt converted to one by `catk_python` (`ckpt_to_npz`)."""
  import tempfile

  import numpy as np

  from decompgail_jax.errors import UserError
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: checkpoint not found")
  if not path.endswith(".npz"):
    with tempfile.TemporaryDirectory() as d:
      ckpt_to_npz(path, catk_python, os.path.join(d, "sd.npz"))
      return read_catk_checkpoint(os.path.join(d, "sd.npz"))
  meta = (DECODER_KEY, "__agent_token_file__", "__step__")
  with np.load(path, allow_pickle=False) as z:
    if DECODER_KEY not in z.files:
      raise UserError(f"{path}: field {DECODER_KEY!r} missing (the decoder config as JSON)")
    decoder = json.loads(str(z[DECODER_KEY]))
    agent_file = str(z["__agent_token_file__"]) if "__agent_token_file__" in z.files else ""
    step = int(z["__step__"]) if "__step__" in z.files else 0
    sd = {k: z[k] for k in z.files if k not in meta}
  return sd, decoder, agent_file or None, step


def read_token_files(folder: str, agent_file: str, map_file: str):
  """Our `Vocab` (agent tokens and map templates) from CAT-K's token files in `folder`."""
  import pickle

  from decompgail_jax.errors import UserError
  from decompgail_jax.tokens.map_templates import load_templates
  from decompgail_jax.tokens.vocab import vocab_from_catk_boxes
  agent_path = os.path.join(folder, agent_file)
  if not os.path.isfile(agent_path):
    raise FileNotFoundError(f"{agent_path}: CAT-K agent token file not found")
  try:
    with open(agent_path, "rb") as f:
      d = pickle.load(f)  # CAT-K's token files are pickles of numpy arrays: read only files you trust
  except Exception as e:
    raise UserError(f"{agent_path}: not a CAT-K agent token file ({type(e).__name__}: {e})") from None
  if not isinstance(d, dict) or "token_all" not in d:
    raise UserError(f"{agent_path}: field 'token_all' missing (not a CAT-K agent token file)")
  return vocab_from_catk_boxes(d["token_all"], load_templates(os.path.join(folder, map_file)))


def import_checkpoint(checkpoint: str, tokens_dir: str, workdir: str, config_spec: str = DEFAULT_CONFIG,
                      agent_tokens: str | None = None, map_tokens: str = MAP_TOKENS, overrides=(),
                      catk_python: str | None = None) -> dict:
  """Converts and writes the workdir; returns a summary {step, params, vocab_hash, model, ignored}."""
  import jax
  import jax.numpy as jnp
  import ml_collections

  from decompgail_jax.configlib import load_config
  from decompgail_jax.data import scene as scene_lib
  from decompgail_jax.errors import UserError
  from decompgail_jax.models import catk_weights as cw
  from decompgail_jax.models import policy as pol
  from decompgail_jax.tokens import agent as agent_tok
  from decompgail_jax.tokens.vocab import save_vocab
  from decompgail_jax.train import checkpointing

  sd, decoder, named_agent_file, step = read_catk_checkpoint(checkpoint, catk_python)
  vocab = read_token_files(tokens_dir, agent_tokens or named_agent_file or AGENT_TOKENS, map_tokens)
  try:
    mcfg = cw.catk_model_config({**decoder, "n_token_agent": vocab.size})
  except (cw.CatkWeightError, ValueError) as e:
    raise UserError(f"{checkpoint}: {e}") from None
  config = load_config(config_spec, overrides)
  config.model = ml_collections.ConfigDict(dataclasses.asdict(mcfg))
  config.tokens.vocab_size = vocab.size
  os.makedirs(workdir, exist_ok=True)
  vocab_path = os.path.abspath(os.path.join(workdir, VOCAB_FILE))
  save_vocab(vocab, vocab_path)
  config.tokens.vocab_path = vocab_path
  model = pol.SmartPolicy(mcfg)
  table = agent_tok.vocab_table(vocab)
  zero = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), scene_lib.abstract_scene(config.data))
  fresh = jax.device_get(pol.init_params(model, table, 0, zero))
  try:
    params = cw.convert_state_dict(sd, mcfg, fresh)
  except cw.CatkWeightError as e:
    raise UserError(f"{checkpoint}: {e}") from None
  ckpt = checkpointing.Checkpointer(workdir, config=config, vocab_hash=vocab.content_hash, keep=1, keep_best=0,
                                    async_save=False)
  try:
    ckpt.save(step, {"params": params})
  finally:
    ckpt.close()
  return {"step": step, "params": checkpointing.count_params(params), "vocab_hash": vocab.content_hash,
          "model": mcfg.name, "hidden_dim": mcfg.hidden_dim, "agent_layers": mcfg.num_agent_layers}


def main(argv) -> int:
  p = make_parser("import_catk", __doc__.splitlines()[0])
  p.add_argument("--checkpoint", required=True, help="CAT-K Lightning .ckpt (read with --catk-python) or .npz state dict")
  p.add_argument("--catk-python", default=None, help="CAT-K's python (torch): converts a .ckpt with tools/catk_ckpt_to_npz.py")
  p.add_argument("--catk-tokens", required=True, help="folder with CAT-K's token files (CATK/src/smart/tokens)")
  p.add_argument("--workdir", required=True, help="output run directory")
  p.add_argument("--config", default=DEFAULT_CONFIG, help=f"base run config (data, tokens, train); default {DEFAULT_CONFIG}")
  p.add_argument("--agent-tokens", default=None, help=f"agent token file name (default: the checkpoint's, else {AGENT_TOKENS})")
  p.add_argument("--map-tokens", default=MAP_TOKENS, help=f"map template file name (default {MAP_TOKENS})")
  p.add_argument("overrides", nargs="*", help="overrides of --config fields key=value (e.g. data.max_agents=128)")
  a = p.parse_args(argv)
  out = import_checkpoint(a.checkpoint, a.catk_tokens, a.workdir, a.config, a.agent_tokens, a.map_tokens,
                          a.overrides, a.catk_python)
  print(f"{a.workdir}: step {out['step']}, {out['params']:,} parameters, vocabulary {out['vocab_hash']} "
        f"(hidden {out['hidden_dim']}, {out['agent_layers']} agent blocks)")
  return 0


if __name__ == "__main__":
  run(main)
