"""A CAT-K Lightning checkpoint -> the .npz that bin/import_catk reads. Runs in CAT-K's own environment
(torch, omegaconf), never in the project's: bin/import_catk --catk-python PY calls it, or run it by hand.

  CATK_VENV/bin/python tools/catk_ckpt_to_npz.py epoch_63.ckpt OUT.npz

OUT.npz: the `encoder.*` tensors as float32 arrays under their names, and "__decoder_config__" (the
decoder config, JSON), "__agent_token_file__" (the token file the config names, "" if none) and
"__step__" (Lightning's global_step). Errors are one line on stderr, exit status 2.
"""
import json
import os
import sys


def _plain(x):
  """OmegaConf containers (a Lightning checkpoint's hyper-parameters) as plain dicts."""
  try:
    from omegaconf import DictConfig, ListConfig, OmegaConf
    if isinstance(x, (DictConfig, ListConfig)):
      return OmegaConf.to_container(x, resolve=True)
  except ImportError:
    pass
  return x


def convert(path: str, out: str) -> None:
  import numpy as np
  try:
    import torch
  except ImportError:
    raise SystemExit(f"{path}: reading a CAT-K Lightning checkpoint needs torch: run this with CAT-K's python")
  try:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)  # Lightning pickles its hyper-parameters
  except Exception as e:
    raise SystemExit(f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})")
  if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
    raise SystemExit(f"{path}: field 'state_dict' missing (not a Lightning checkpoint)")
  model_cfg = _plain((ckpt.get("hyper_parameters") or {}).get("model_config") or {})
  if "decoder" not in model_cfg:
    raise SystemExit(f"{path}: field 'hyper_parameters.model_config.decoder' missing")
  sd = {k: v.detach().cpu().float().numpy() for k, v in ckpt["state_dict"].items() if k.startswith("encoder.")}
  agent_file = (model_cfg.get("token_processor") or {}).get("agent_token_file") or ""
  tmp = f"{out}.tmp-{os.getpid()}.npz"
  np.savez(tmp, **sd, __decoder_config__=json.dumps(dict(model_cfg["decoder"])),
           __agent_token_file__=str(agent_file), __step__=np.int64(ckpt.get("global_step", 0)))
  os.replace(tmp, out)


if __name__ == "__main__":
  if len(sys.argv) != 3:
    raise SystemExit("usage: catk_ckpt_to_npz.py CHECKPOINT.ckpt OUT.npz")
  try:
    convert(sys.argv[1], sys.argv[2])
  except SystemExit as e:
    print(f"catk_ckpt_to_npz: error: {e.code}", file=sys.stderr)
    sys.exit(2)
