"""Resuming a run with other training settings than its checkpoint's is refused unless asked for.

A resumed run is exact only under the settings it started with: a changed learning rate, schedule
length, batch or seed silently makes a run that matches neither the old settings nor the new. The
checkpoint stores its config (`checkpointing.Checkpointer`); `check_resume` compares it with the
current one, field by field, ignoring the operational fields that do not change what is trained
(logging, evaluation and checkpoint cadence, progress bars, loader threads, cache paths).
Fields missing from the stored config (added to the code after the checkpoint was written) are
not compared.
"""
from __future__ import annotations

from typing import Any, Iterable

from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing

# Dotted prefixes that may differ on resume (a prefix covers its subtree).
BC_FREE = ("train.log_every", "train.eval_every", "train.eval_max_batches", "train.checkpoint_every", "train.keep",
           "train.keep_best", "train.async_checkpoint", "train.progress", "train.tensorboard", "train.train_cache",
           "train.eval_cache", "train.init_checkpoint", "train.init_step", "train.fast_compile", "data.loader")
GAIL_FREE = ("gail.log_every", "gail.eval_every", "gail.eval_num_scenes", "gail.eval_batch", "gail.eval_seed",
             "gail.eval_threads", "gail.checkpoint_every", "gail.keep", "gail.progress", "gail.tensorboard",
             "gail.train_cache", "gail.eval_cache", "gail.init_step", "gail.fast_compile", "eval_rollout", "data.loader")
FLAG = "--allow-config-change"


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(tree, dict):
    out = {}
    for k, v in tree.items():
      out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out
  return {prefix: tree}


def config_changes(stored: dict, current: Any, free: Iterable[str]) -> list[tuple[str, Any, Any]]:
  """[(dotted field, stored value, current value)] for the fields that differ, in sorted order,
  leaving out `free` prefixes and fields the stored config does not have."""
  free = tuple(free)
  old, new = _flatten(stored or {}), _flatten(checkpointing.config_to_json(current))
  is_free = lambda k: any(k == f or k.startswith(f + ".") for f in free)
  return [(k, old[k], new.get(k, "<absent>")) for k in sorted(old)
          if k in new and old[k] != new[k] and not is_free(k)]


def check_resume(stored: dict, current: Any, free: Iterable[str], *, allow: bool, where: str) -> list[str]:
  """Raises UserError naming the changed fields unless `allow`; returns them as 'field: old -> new'
  lines (empty when nothing changed) for the caller to report."""
  changes = [f"{k}: {a!r} -> {b!r}" for k, a, b in config_changes(stored, current, free)]
  if changes and not allow:
    shown = "; ".join(changes[:4]) + (f"; and {len(changes) - 4} more" if len(changes) > 4 else "")
    raise UserError(f"{where}: the checkpoint was trained with other settings ({shown}); resuming would match "
                    f"neither run: use the checkpoint's settings, a new workdir, or {FLAG} to continue anyway")
  return changes
