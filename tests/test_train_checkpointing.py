"""Checkpointing: keep-last-N plus best retention, exact state round trip, vocab-hash check, params."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing as ck, mesh as mesh_lib, state as state_lib


def _init(key):
  return {"dense": {"kernel": jax.random.normal(key, (3, 4)), "bias": jnp.zeros(4)}}


@pytest.fixture(scope="module")
def setup():
  mesh = mesh_lib.make_mesh(jax.devices()[:1])
  tx = optax.adamw(1e-3)
  key = jax.random.key(7)
  state = state_lib.create_train_state(_init, tx, key, mesh)
  abstract = state_lib.abstract_train_state(_init, tx, key, mesh)
  return state, abstract


def test_keep_last_n_plus_best(tmp_path, setup):
  state, _ = setup
  c = ck.Checkpointer(tmp_path, config={"train": {"lr": 1e-3}}, vocab_hash="v1", keep=2, keep_best=1)
  # steps 1..6; validation metrics on odd steps only: val_loss 3.0 (1), 1.0 (3), 2.0 (5).
  for step in range(1, 7):
    metrics = {"val_loss": {1: 3.0, 3: 1.0, 5: 2.0}[step]} if step % 2 else None
    c.save(step, state.replace(step=jnp.int32(step)), metrics=metrics)
  c.wait()
  # last 2 = {5, 6}; best by val_loss (min) = 3 (1.0); 1, 2, 4 deleted.
  assert c.all_steps() == [3, 5, 6]
  assert c.best_step() == 3
  assert c.read_meta(3) == {"vocab_hash": "v1", "step": 3, "metrics": {"val_loss": 1.0}}
  assert c.read_config(6) == {"train": {"lr": 1e-3}}
  c.close()
  # The ranking survives reopening the directory (metrics are stored with the checkpoints).
  c2 = ck.Checkpointer(tmp_path, keep=2, keep_best=1)
  c2.save(7, state, metrics=None)
  c2.wait()
  assert c2.all_steps() == [3, 6, 7]
  c2.close()
  params = ck.restore_params(tmp_path, "best")
  np.testing.assert_array_equal(np.asarray(params["dense"]["kernel"]), np.asarray(state.params["dense"]["kernel"]))
  assert ck.count_params(params) == 3 * 4 + 4


def test_state_round_trip_is_exact(tmp_path, setup):
  state, abstract = setup
  # Advance the optimizer once so its moments are non-trivial.
  tx = optax.adamw(1e-3)
  grads = jax.tree.map(jnp.ones_like, state.params)
  upd, opt = tx.update(grads, state.opt_state, state.params)
  s1 = state.replace(step=jnp.int32(5), params=optax.apply_updates(state.params, upd), opt_state=opt,
                     key=jax.random.fold_in(state.key, 3))
  c = ck.Checkpointer(tmp_path, vocab_hash="v1")
  c.save(5, s1)
  c.close()
  r = ck.restore_latest(tmp_path, abstract, vocab_hash="v1")
  assert jax.dtypes.issubdtype(r.key.dtype, jax.dtypes.prng_key)   # typed key restored
  a = jax.device_get((s1.step, s1.params, s1.opt_state, jax.random.key_data(s1.key)))
  b = jax.device_get((r.step, r.params, r.opt_state, jax.random.key_data(r.key)))
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert r.params["dense"]["kernel"].sharding == abstract.params["dense"]["kernel"].sharding
  # restore_params accepts the workdir, its checkpoints/ directory or one step directory.
  for path in (tmp_path, tmp_path / "checkpoints", tmp_path / "checkpoints" / "5"):
    p = ck.restore_params(path)
    np.testing.assert_array_equal(np.asarray(p["dense"]["bias"]), np.asarray(s1.params["dense"]["bias"]))


def test_vocab_hash_mismatch_is_one_line_user_error(tmp_path, setup):
  state, abstract = setup
  c = ck.Checkpointer(tmp_path, vocab_hash="aaaa")
  c.save(1, state)
  c.close()
  with pytest.raises(ck.VocabularyMismatchError) as e:
    ck.restore_latest(tmp_path, abstract, vocab_hash="bbbb")
  assert isinstance(e.value, UserError)
  msg = str(e.value)
  assert "\n" not in msg and "aaaa" in msg and "bbbb" in msg and "checkpoints/1" in msg
  with pytest.raises(ck.VocabularyMismatchError):
    ck.restore_params(tmp_path, vocab_hash="bbbb")
  assert ck.restore_latest(tmp_path / "empty", abstract) is None   # nothing to resume from
  with pytest.raises(FileNotFoundError):
    ck.restore_params(tmp_path / "missing")
