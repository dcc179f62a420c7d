"""The one module that talks to Orbax: save / restore train states, configs and the vocabulary hash.

Layout: `<workdir>/checkpoints/<step>/{state,config,meta}` written by an Orbax `CheckpointManager`
with a Composite of `StandardSave` (the train state, PRNG keys stored as key data) and two
`JsonSave` items (the config, and `{"vocab_hash", "step", "metrics", "digest"}`). Retention: the last
`keep` checkpoints plus the `keep_best` best by a validation metric. Saves are asynchronous;
`wait()` blocks until the last one is on disk. A later move to the Orbax v1 API touches only here.

Integrity: "digest" holds a sha256 per array leaf of the saved state, hashed from the host copy at
save time and committed by Orbax with the arrays (so it cannot describe a half-written step).
Every restore checks it (checkpoints without one, from older versions, skip that check), refuses
non-finite values, and turns unreadable files and another model's tree into one-line UserErrors.
"""
from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import re
import sys
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm

from decompgail_jax import pretrained
from decompgail_jax.errors import UserError

CHECKPOINT_SUBDIR = "checkpoints"
_ITEMS = ("state", "config", "meta")
DIGEST_KEY = "digest"  # in meta: {"algorithm": "sha256", "leaves": {leaf path: [dtype, hex digest]}}
_log = logging.getLogger(__name__)


class VocabularyMismatchError(UserError):
  """A checkpoint made with another motion vocabulary than the one configured now."""


class CorruptCheckpointError(UserError):
  """A checkpoint whose files cannot be read, differ from their digest or hold NaN / inf."""


def _leaf_name(path) -> str:
  """'params/dense/kernel' for a key path; the same for the train state and Orbax's metadata tree."""
  parts = []
  for k in path:
    for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey, SequenceKey
      if hasattr(k, attr):
        parts.append(str(getattr(k, attr)))
        break
    else:
      parts.append(str(k))
  return "/".join(parts)


def _host_leaves(tree: Any) -> list[tuple[str, np.ndarray | None]]:
  """(leaf path, host numpy copy) per leaf; None for a leaf sharded over processes (no host has it)."""
  flat = jax.tree_util.tree_flatten_with_path(tree)[0]

  def local(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
      return x.addressable_data(0) if x.is_fully_replicated else None
    return x
  values = jax.device_get([local(x) for _, x in flat])  # one batched transfer
  return [(_leaf_name(p), None if v is None else np.asarray(v)) for (p, _), v in zip(flat, values)]


def _sha256(a: np.ndarray) -> str:
  return hashlib.sha256(np.ascontiguousarray(a).reshape(-1).view(np.uint8)).hexdigest()


def _digest(saveable: Any) -> dict:
  leaves = {name: [str(v.dtype), _sha256(v)] for name, v in _host_leaves(saveable) if v is not None}
  return {"algorithm": "sha256", "leaves": leaves}


def _first_line(e: object, limit: int = 200) -> str:
  text = " ".join(str(e).split()) or type(e).__name__
  return text if len(text) <= limit else text[:limit] + "..."


def _read_failure(e: BaseException) -> str:
  """'leaf params/dense/kernel: <TensorStore's reason>' from a failed restore (its root cause names the leaf)."""
  root = e
  for _ in range(8):
    if (root.__cause__ or root.__context__) is None:
      break
    root = root.__cause__ or root.__context__
  text = " ".join(str(root).split()).split(" See full TensorStore details")[0]
  m = re.search(r'Error reading "([^"/]+)/', text)
  leaf = f"leaf {m.group(1).replace('.', '/')}: " if m else ""
  return f"{leaf}{type(root).__name__}: {_first_line(text, 160)}"


def _quiet_failed_reads() -> None:
  """A failed restore leaves Orbax's other array reads as coroutines that print 'Exception ignored'
  tracebacks when they are collected (often at exit); the failure is already reported as one line,
  so those of Orbax's coroutines are dropped (every other unraisable error still reaches the old hook)."""
  prev = sys.unraisablehook
  if getattr(prev, "_orbax_quiet", False):
    return

  def hook(u):
    code = getattr(getattr(u, "object", None), "cr_code", None)
    if "orbax" not in getattr(code, "co_filename", ""):
      prev(u)
  hook._orbax_quiet = True
  sys.unraisablehook = hook


def _os_error(e: BaseException) -> OSError | None:
  """The OSError behind `e` (itself, or its cause / context), if any."""
  seen = 0
  while e is not None and seen < 8:
    if isinstance(e, OSError):
      return e
    e, seen = e.__cause__ or e.__context__, seen + 1
  return None


def _is_key(x: Any) -> bool:
  return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_saveable(tree: Any) -> Any:
  """Typed PRNG keys -> their uint32 key data (what Orbax stores)."""
  return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _key_impl(abstract_key: jax.ShapeDtypeStruct) -> str:
  impl = []
  jax.eval_shape(lambda k: impl.append(str(jax.random.key_impl(k))) or 0, abstract_key)
  return impl[0]


def _abstract_saveable(abstract: Any) -> Any:
  def conv(x):
    if not _is_key(x):
      return x
    data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(x.shape, x.dtype))
    return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=getattr(x, "sharding", None))
  return jax.tree.map(conv, abstract)


def _from_saveable(abstract: Any, restored: Any) -> Any:
  return jax.tree.map(lambda a, r: jax.random.wrap_key_data(r, impl=_key_impl(a)) if _is_key(a) else r,
                      abstract, restored)


def _has_steps(path: str) -> bool:
  return os.path.isdir(path) and any(n.isdigit() for n in os.listdir(path))


class _DropNoise(logging.Filter):
  """Orbax logs a warning for every save without metrics; ours are intentional (non-eval steps).
  Its error logs with tracebacks go too: Checkpointer raises the same error, as one line."""
  _NOISE = ("did not provide metrics",)

  def filter(self, record: logging.LogRecord) -> bool:
    msg = record.getMessage()
    if record.exc_info and "orbax" in (record.pathname or ""):
      return False  # a failed background save or read: Checkpointer raises it again, as one line
    return not any(n in msg for n in self._NOISE)


def _quiet_orbax_logs() -> None:
  absl_logger = logging.getLogger("absl")
  if not any(isinstance(f, _DropNoise) for f in absl_logger.filters):
    absl_logger.addFilter(_DropNoise())


def _metric_fn(name: str):
  def fn(metrics: Mapping[str, Any]) -> float:
    value = metrics.get(name)
    return float("inf") if value is None else float(value)
  return fn


class Checkpointer:
  """Periodic async checkpoints of a train state under `<workdir>/checkpoints`.

  Args:
    workdir: the run directory.
    config: the run's config (a ConfigDict or dict; stored as JSON with every checkpoint).
    vocab_hash: hash of the motion vocabulary (stored; a mismatch on restore is a UserError).
    keep: how many of the most recent checkpoints to keep.
    keep_best: how many best-by-`best_metric` checkpoints to keep in addition (0: none).
    best_metric / best_mode: the metric passed to `save(..., metrics=...)` and "min" or "max".
    async_save: write in a background thread (call `wait()` before reading the files).
    read_only: open an existing directory for restoring only (never creates it).
  """

  def __init__(self, workdir: str | os.PathLike, *, config: Any = None, vocab_hash: str = "",
               keep: int = 3, keep_best: int = 1, best_metric: str = "val_loss", best_mode: str = "min",
               async_save: bool = True, read_only: bool = False):
    if best_mode not in ("min", "max"):
      raise UserError(f"config: checkpoint best_mode must be 'min' or 'max', got {best_mode!r}")
    self.directory = os.path.join(os.path.abspath(os.fspath(workdir)), CHECKPOINT_SUBDIR)
    self.vocab_hash = str(vocab_hash)
    self.best_metric, self.best_mode = best_metric, best_mode
    self._config_json = config_to_json(config)
    policies = [ocm.LatestN(n=max(1, int(keep)))]
    if keep_best > 0:
      policies.append(ocm.BestN(get_metric_fn=_metric_fn(best_metric), reverse=best_mode == "min",
                                n=int(keep_best), keep_checkpoints_without_metrics=False))
    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocm.AnyPreservationPolicy(policies), enable_async_checkpointing=async_save,
        create=not read_only, best_fn=_metric_fn(best_metric), best_mode=best_mode)
    handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler()}
    _quiet_orbax_logs()
    self._mngr = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

  # --- saving -------------------------------------------------------------------------------
  def save(self, step: int, state: Any, metrics: Mapping[str, float] | None = None) -> bool:
    """Starts an (async) save of `state` at `step`; `metrics` (validation) rank the best ones."""
    metrics = None if metrics is None else {k: float(v) for k, v in metrics.items()}
    saveable = _to_saveable(state)
    meta = {"vocab_hash": self.vocab_hash, "step": int(step), "metrics": metrics, DIGEST_KEY: _digest(saveable)}
    args = ocp.args.Composite(state=ocp.args.StandardSave(saveable),
                              config=ocp.args.JsonSave(self._config_json), meta=ocp.args.JsonSave(meta))
    try:
      return self._mngr.save(int(step), args=args, metrics=metrics, force=True)
    except Exception as e:  # a failed earlier async save surfaces here too
      raise self._write_error(e) or e

  def wait(self) -> None:
    try:
      self._mngr.wait_until_finished()
    except Exception as e:
      raise self._write_error(e) or e

  def close(self) -> None:
    try:
      self.wait()
    except BaseException:
      try:
        self._mngr.close()
      except Exception:  # the same failed save again: raised once, below
        pass
      raise
    self._mngr.close()

  def _write_error(self, e: BaseException) -> UserError | None:
    """A full disk (or any OS error) while writing: one line; Orbax never renamed the step into place."""
    os_err = _os_error(e)
    if os_err is None:
      return None
    full = os_err.errno in (errno.ENOSPC, errno.EDQUOT)
    why = "no space left on device" if full else _first_line(os_err)
    try:
      last = list(self._mngr.all_steps())
    except Exception:
      last = []
    kept = f"the last complete checkpoint is step {max(last)}" if last else "no complete checkpoint was written"
    return UserError(f"{self.directory}: writing a checkpoint failed: {why} ({kept}"
                     f"{'; free space and rerun to resume' if full else ''})")

  # --- querying -----------------------------------------------------------------------------
  def all_steps(self) -> list[int]:
    return sorted(self._mngr.all_steps())

  def latest_step(self) -> int | None:
    return self._mngr.latest_step()

  def best_step(self) -> int | None:
    """The kept step with the best `best_metric` (None when no checkpoint has metrics)."""
    scored = []
    for s in self.all_steps():
      m = self.read_meta(s).get("metrics") or {}
      if self.best_metric in m:
        scored.append((m[self.best_metric], s))
    if not scored:
      return None
    best = min(scored) if self.best_mode == "min" else max(scored)
    return best[1]

  def read_meta(self, step: int) -> dict:
    """{"vocab_hash", "step", "metrics"} of a step (the integrity digest is left out)."""
    meta = self._read_json(step, "meta")
    meta.pop(DIGEST_KEY, None)
    return meta

  def read_config(self, step: int) -> dict:
    return self._read_json(step, "config")

  def _read_json(self, step: int, item: str) -> dict:
    try:
      out = self._mngr.restore(int(step), args=ocp.args.Composite(**{item: ocp.args.JsonRestore()}))
    except (FileNotFoundError, ValueError, KeyError) as e:
      raise UserError(f"{self.directory}/{step}: checkpoint item {item!r} is missing or unreadable "
                      f"({type(e).__name__})") from None
    return dict(out[item] or {})

  # --- restoring ----------------------------------------------------------------------------
  def check_vocab(self, step: int, vocab_hash: str | None) -> None:
    saved = self.read_meta(step).get("vocab_hash", "")
    if vocab_hash is not None and saved != vocab_hash:
      raise VocabularyMismatchError(
          f"{self.directory}/{step}: checkpoint vocabulary hash {saved or '<none>'} differs from the "
          f"configured vocabulary's {vocab_hash or '<none>'} (tokens.vocab_path)")

  def restore(self, step: int, abstract_state: Any, vocab_hash: str | None = None) -> Any:
    """Restores the state at `step` with the shapes/dtypes/shardings of `abstract_state`.

    One-line UserErrors: another vocabulary, another params tree or shape (another model preset),
    unreadable files, leaves that differ from the saved digest, NaN / inf values."""
    self.check_vocab(step, vocab_hash)
    abstract = _abstract_saveable(abstract_state)
    self._check_tree(step, abstract)
    restored = self._restore_state(step, abstract)
    return _from_saveable(abstract_state, restored)

  def _where(self, step: int) -> str:
    return f"{self.directory}/{step}"

  def _check_step(self, step: int) -> None:
    steps = self.all_steps()
    if int(step) not in steps:
      raise UserError(f"{self.directory}: no checkpoint at step {step} (kept: {', '.join(map(str, steps)) or 'none'})")

  def _state_metadata(self, step: int) -> Any:
    """Orbax's metadata tree of the saved state (ArrayMetadata leaves: shape, dtype)."""
    self._check_step(step)
    try:
      meta = self._mngr.item_metadata(int(step))["state"]
    except Exception as e:  # corrupt _METADATA: JSON / Unicode errors, missing files
      raise CorruptCheckpointError(f"{self._where(step)}: checkpoint metadata cannot be read, it is damaged or "
                                   f"incomplete ({type(e).__name__}: {_first_line(e)})") from None
    if meta is None:
      raise CorruptCheckpointError(f"{self._where(step)}: checkpoint has no state item")
    return meta.tree if hasattr(meta, "tree") else meta

  def _check_tree(self, step: int, abstract: Any) -> None:
    """The saved tree must be the one asked for (same leaves, same shapes): else name the first difference."""
    saved = {_leaf_name(p): tuple(getattr(m, "shape", ()) or ())
             for p, m in jax.tree_util.tree_flatten_with_path(self._state_metadata(step))[0]}
    want = {_leaf_name(p): tuple(a.shape) for p, a in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    workdir = os.path.dirname(self.directory)
    hint = "was it written with another model preset or optimizer? use the same config or a new workdir"
    for name, shape in want.items():
      if name not in saved:
        raise UserError(f"{workdir}: checkpoint step {step} has no leaf {name} ({hint})")
      if saved[name] != shape:
        raise UserError(f"{workdir}: checkpoint step {step} leaf {name} has shape {saved[name]}, this run's has "
                        f"{shape} ({hint})")
    extra = [n for n in saved if n not in want]
    if extra:
      raise UserError(f"{workdir}: checkpoint step {step} has leaf {extra[0]} that this run's state lacks ({hint})")

  def _restore_state(self, step: int, abstract: Any) -> Any:
    """Restores the saveable state tree and verifies it (digest, finite values)."""
    digest = self._read_json(step, "meta").get(DIGEST_KEY)
    why = None
    try:
      restored = self._mngr.restore(int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    except UserError:
      raise
    except Exception as e:  # TensorStore / zarr / JSON errors of damaged or truncated files
      _quiet_failed_reads()  # before `e` (and the reads it holds) is freed
      why = _read_failure(e)
    if why is not None:
      raise CorruptCheckpointError(f"{self._where(step)}: checkpoint cannot be read, it is damaged or incomplete "
                                   f"({why})")
    self._verify(step, restored["state"], digest)
    return restored["state"]

  def _verify(self, step: int, tree: Any, digest: dict | None) -> None:
    """Every leaf as saved (when the checkpoint has a digest) and finite."""
    saved = (digest or {}).get("leaves", {})
    leaves = _host_leaves(tree)
    for name, v in leaves:
      want = saved.get(name)
      if v is not None and want is not None and want[0] == str(v.dtype) and want[1] != _sha256(v):
        raise CorruptCheckpointError(f"{self._where(step)}: checkpoint is damaged: leaf {name} differs from the "
                                     f"sha256 digest written when it was saved")
    for name, v in leaves:
      if v is not None and jax.dtypes.issubdtype(v.dtype, np.inexact) and not np.all(np.isfinite(v)):
        raise CorruptCheckpointError(f"{self._where(step)}: checkpoint leaf {name} has non-finite values "
                                     f"(NaN or inf); refusing to restore it")


def config_to_json(config: Any) -> dict:
  """The config as the JSON dict stored with every checkpoint ({} for None)."""
  if config is None:
    return {}
  if hasattr(config, "to_json_best_effort"):
    return json.loads(config.to_json_best_effort())
  return json.loads(json.dumps(config, default=str))


def restore_latest(workdir: str | os.PathLike, abstract_state: Any, vocab_hash: str | None = None) -> Any | None:
  """The newest train state under `<workdir>/checkpoints`, or None when there is none."""
  directory = os.path.join(os.fspath(workdir), CHECKPOINT_SUBDIR)
  if not _has_steps(directory):
    return None
  ckpt = Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    step = ckpt.latest_step()
    return None if step is None else ckpt.restore(step, abstract_state, vocab_hash)
  finally:
    ckpt.close()


def resolve_checkpoint(checkpoint_dir: str | os.PathLike) -> str:
  """A checkpoint folder, or a shipped policy's folder for its name (`decompgail_jax.pretrained`)."""
  return pretrained.resolve(checkpoint_dir)


def list_steps(checkpoint_dir: str | os.PathLike) -> tuple[list[int], int | None]:
  """(kept steps in order, the best step or None) of a workdir / checkpoints dir / shipped name."""
  workdir, _ = _resolve(checkpoint_dir, "latest")
  ckpt = Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    return ckpt.all_steps(), ckpt.best_step()
  finally:
    ckpt.close()


def resolve_step(checkpoint_dir: str | os.PathLike, step: int | str | None) -> tuple[str, int]:
  """(workdir, step number) of a checkpoint folder or shipped name; step: an int, "latest" or "best"."""
  return _resolve(checkpoint_dir, step)


def _resolve(checkpoint_dir: str | os.PathLike, step: int | str | None) -> tuple[str, int]:
  """(`workdir` holding `checkpoints/`, step) from a workdir, a checkpoints dir, a step dir or a
  shipped policy's name."""
  path = os.path.abspath(resolve_checkpoint(checkpoint_dir))
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{path}: checkpoint directory not found")
  if os.path.basename(path).isdigit() and os.path.isdir(os.path.join(path, "state")):
    root, step = os.path.dirname(path), int(os.path.basename(path))
  elif _has_steps(os.path.join(path, CHECKPOINT_SUBDIR)):
    root = os.path.join(path, CHECKPOINT_SUBDIR)
  elif _has_steps(path):
    root = path
  else:
    raise UserError(f"{path}: no Orbax checkpoint steps found")
  workdir = os.path.dirname(root)
  if os.path.basename(root) != CHECKPOINT_SUBDIR:
    raise UserError(f"{root}: expected a '{CHECKPOINT_SUBDIR}' directory written by Checkpointer")
  if step is None or step == "latest" or step == "best":
    ckpt = Checkpointer(workdir, keep_best=0, read_only=True)
    try:
      chosen = ckpt.best_step() if step == "best" else ckpt.latest_step()
      chosen = ckpt.latest_step() if chosen is None else chosen
    finally:
      ckpt.close()
    step = chosen
  return workdir, int(step)


def restore_params(checkpoint_dir: str | os.PathLike, step: int | str | None = None,
                   vocab_hash: str | None = None) -> Any:
  """The params (numpy-backed jax arrays on the default device) of a saved train state.

  `checkpoint_dir` is a workdir, its `checkpoints/` directory or one step directory; `step` is
  an int, "latest" (default) or "best". Needs no model code, so it serves research code,
  submissions and parameter counting.
  """
  workdir, step = _resolve(checkpoint_dir, step)
  ckpt = Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    ckpt.check_vocab(step, vocab_hash)
    tree = ckpt._state_metadata(step)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), tree)
    restored = ckpt._restore_state(step, abstract)
  finally:
    ckpt.close()
  return restored["params"]


def read_checkpoint_config(checkpoint_dir: str | os.PathLike, step: int | str | None = None) -> dict:
  """The config (as a dict) stored with a checkpoint."""
  workdir, step = _resolve(checkpoint_dir, step)
  ckpt = Checkpointer(workdir, keep_best=0, read_only=True)
  try:
    return ckpt.read_config(step)
  finally:
    ckpt.close()


def count_params(params: Any) -> int:
  return int(sum(np.size(x) for x in jax.tree.leaves(params)))
