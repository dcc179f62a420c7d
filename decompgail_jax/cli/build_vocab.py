"""bin/build_vocab --cache DIR --output FILE: k-disks motion vocabulary from a preprocessed split.

Reads the cache (ArrayRecord shards, decompgail_jax.data.cache) or a folder of `*.npz` files each
holding one Scene's fields, collects 0.5 s snippets, clusters them per type, writes the versioned
`.npz`, then tokenizes (up to --eval-scenes) scenes with it and prints the tokenization error (mean /
max corner distance of valid tokens) and token usage per type.
"""
from __future__ import annotations

import glob
import os

import numpy as np
from tqdm import tqdm

from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.errors import UserError


def _scene_source(path: str):
  """A sequence of numpy Scenes: the cache's data source, or a folder of per-scene `.npz`."""
  from decompgail_jax.data.scene import Scene
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: cache folder not found")
  npz = sorted(glob.glob(os.path.join(path, "*.npz"))) if os.path.isdir(path) else []
  if npz:
    class _Npz:
      def __len__(self):
        return len(npz)

      def __getitem__(self, i):
        try:
          with np.load(npz[i], allow_pickle=False) as z:
            return Scene.from_dict({k: z[k] for k in z.files})
        except KeyError as e:
          raise UserError(f"{npz[i]}: scene field {e} missing") from None
    return _Npz()
  from decompgail_jax.data.cache import SceneDataSource
  return SceneDataSource(path)


def main(argv) -> int:
  p = make_parser("build_vocab", "Build the k-disks motion-token vocabulary from a preprocessed split.")
  p.add_argument("--cache", required=True, help="preprocessed (training) split folder")
  p.add_argument("--output", required=True, help="vocabulary .npz to write")
  p.add_argument("--config", default="", help="config FILE.py[:ARG] whose .tokens section is used "
                 "(default: decompgail_jax.tokens.config.tokens_config())")
  p.add_argument("--max-scenes", type=int, default=0, help="use at most this many scenes (0 = all)")
  p.add_argument("--eval-scenes", type=int, default=200, help="scenes tokenized for the error report")
  p.add_argument("overrides", nargs="*", help="tokens.* overrides, e.g. tokens.vocab_size=512")
  a = p.parse_args(argv)

  from decompgail_jax.tokens import vocab as tv
  from decompgail_jax.tokens.config import TYPE_NAMES, tokens_config
  if a.config:
    from decompgail_jax.configlib import load_config
    cfg = load_config(a.config, a.overrides)
    if "tokens" not in cfg:
      raise UserError(f"{a.config}: no config field 'tokens'")
    tcfg = cfg.tokens
  else:
    import ml_collections
    from decompgail_jax.configlib import apply_overrides
    root = ml_collections.ConfigDict({"tokens": tokens_config()})
    apply_overrides(root, a.overrides, source="build_vocab")
    tcfg = root.tokens

  src = _scene_source(a.cache)
  n = len(src) if a.max_scenes <= 0 else min(a.max_scenes, len(src))
  if n == 0:
    raise UserError(f"{a.cache}: no scenes")
  segs = [[] for _ in range(3)]
  for i in tqdm(range(n), desc="snippets", unit="scene"):
    s = src[i]
    valid = np.asarray(s.agent_valid) & np.asarray(s.agent_mask)[:, None]
    got = tv.collect_segments(np.asarray(s.agent_xyz)[..., :2], np.asarray(s.agent_heading), valid,
                              np.clip(np.asarray(s.agent_type), 0, 2), tcfg)
    for k in range(3):
      segs[k].append(got[k])
  segs = [np.concatenate(x) for x in segs]
  print("snippets per type: " + ", ".join(f"{TYPE_NAMES[k]} {len(segs[k])}" for k in range(3)))
  vocab = tv.build_vocab(segs, tcfg)
  tv.save_vocab(vocab, a.output)
  filled = (vocab.counts == 0).sum(1)
  print(f"wrote {a.output}: {vocab.size} tokens per type, hash {vocab.content_hash}, kinematic filler tokens "
        + ", ".join(f"{TYPE_NAMES[k]} {filled[k]}" for k in range(3)))
  report_tokenization(src, min(n, a.eval_scenes), vocab, float(tcfg.heading_threshold))
  return 0


def report_tokenization(src, n: int, vocab, heading_threshold: float) -> None:
  """Prints mean / max corner error of valid tokens and per-type token usage over n scenes."""
  import jax
  from decompgail_jax.tokens import agent as ta
  from decompgail_jax.tokens.config import TYPE_NAMES
  table = ta.vocab_table(vocab)
  tok = jax.jit(lambda s: ta.tokenize_scene(s, table, heading_threshold))
  errs, used = [[] for _ in range(3)], [np.zeros(vocab.size, np.int64) for _ in range(3)]
  for i in tqdm(range(n), desc="tokenize", unit="scene"):
    t = jax.device_get(tok(src[i]))
    for k in range(3):
      m = t.valid & (t.agent_type == k)[:, None]
      errs[k].append(t.corner_err[m])
      used[k] += np.bincount(t.idx[m], minlength=vocab.size)
  allerr = np.concatenate([np.concatenate(e) for e in errs])
  if allerr.size:
    print(f"tokenization corner error (m, {allerr.size} tokens): mean {allerr.mean():.4f} max {allerr.max():.4f}")
  for k in range(3):
    e = np.concatenate(errs[k])
    if not e.size:
      print(f"  {TYPE_NAMES[k]}: no tokens")
      continue
    u = used[k]
    pr = u[u > 0] / u.sum()
    print(f"  {TYPE_NAMES[k]}: {e.size} tokens, corner error mean {e.mean():.4f} p99 {np.quantile(e, 0.99):.4f} "
          f"max {e.max():.4f}; vocabulary used {int((u > 0).sum())}/{vocab.size}, perplexity "
          f"{float(np.exp(-(pr * np.log(pr)).sum())):.1f}, stand-still share {u[0] / u.sum():.3f}")


if __name__ == "__main__":
  run(main)
