"""bin/model_summary --config configs/FILE.py: the policy's module tree with parameter shapes.

Shapes come from `jax.eval_shape` (nothing is computed). The last line is `params=<int>`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decompgail_jax.cli.common import make_parser, run
from decompgail_jax.configlib import load_config
from decompgail_jax.errors import UserError


def summary_lines(model_cfg) -> tuple[list[str], int]:
  """Indented module tree with per-leaf shapes and per-module totals; returns (lines, total)."""
  from decompgail_jax.models.agent_decoder import AgentInputs
  from decompgail_jax.models.policy import SmartPolicy
  from decompgail_jax.models.presets import ModelConfig
  from decompgail_jax.tokens.map import MapTokens
  try:
    cfg = ModelConfig.from_config(model_cfg)
  except (TypeError, ValueError) as e:
    raise UserError(f"config field 'model': {e}") from None
  A, T, M = 4, 18, 8
  z = lambda *s: jnp.zeros(s, jnp.float32)
  zi = lambda *s: jnp.zeros(s, jnp.int32)
  mt = MapTokens(pos=z(M, 2), theta=z(M), shape=z(M, 6), point_type=zi(M), pl_type=zi(M), light=zi(M),
                 mask=jnp.ones(M, bool))
  ai = AgentInputs(pos=z(A, T, 2), heading=z(A, T), valid=jnp.ones((A, T), bool), token_box=z(A, T, 8),
                   agent_type=zi(A), shape=z(A, 3))
  shapes = jax.eval_shape(SmartPolicy(cfg).init, jax.random.key(0), mt, ai)["params"]
  lines: list[str] = []

  def walk(node, name, depth):
    if hasattr(node, "shape"):
      n = int(np.prod(node.shape))
      lines.append(f"{'  ' * depth}{name}: {tuple(node.shape)} {node.dtype} ({n:,})")
      return n
    idx = len(lines)
    lines.append("")
    total = sum(walk(v, k, depth + 1) for k, v in node.items())
    lines[idx] = f"{'  ' * depth}{name}/ ({total:,})"
    return total

  total = walk(shapes, cfg.name, 0)
  return lines, total


def main(argv) -> int:
  p = make_parser("model_summary", "Print the policy's module tree with parameter shapes.")
  p.add_argument("--config", required=True, help="configs/FILE.py[:ARG]")
  p.add_argument("overrides", nargs="*", help="key=value config overrides")
  a = p.parse_args(argv)
  cfg = load_config(a.config, a.overrides)
  if "model" not in cfg:
    raise UserError(f"{a.config}: no config field 'model'")
  lines, total = summary_lines(cfg.model)
  print("\n".join(lines))
  print(f"params={total}")
  return 0


if __name__ == "__main__":
  run(main)
