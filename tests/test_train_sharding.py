"""The jitted BC step over 8 fake CPU devices (batch sharded, params replicated) == on 1 device."""
import jax
import numpy as np

from decompgail_jax.train import bc, mesh as mesh_lib, optim, state as state_lib, toy
from decompgail_jax.train.task import DataSpec


def _one_step(devices, cfg):
  mesh = mesh_lib.make_mesh(devices)
  task = toy.make_task(cfg, DataSpec(host_batch=8))
  tx = optim.policy_optimizer(cfg.train)
  key = jax.random.key(0)
  abstract = state_lib.abstract_train_state(task.init_params, tx, key, mesh)
  state = state_lib.create_train_state(task.init_params, tx, key, mesh)
  steps = bc.make_steps(task, tx, cfg.train, mesh, abstract)
  batch = mesh_lib.shard_batch(next(task.train_batches(0)), mesh)
  assert batch.x.sharding.spec == jax.sharding.PartitionSpec("data")
  state, metrics = steps.train(state, batch)
  leaf = jax.tree.leaves(state.params)[0]
  assert leaf.sharding.is_fully_replicated
  ev = steps.eval(state.params, batch)
  return jax.device_get((state.params, state.opt_state, metrics, ev))


def test_sharded_step_equals_single_device():
  assert jax.device_count() == 8, "tests/conftest.py should give 8 CPU devices"
  cfg = toy.toy_bc_config()
  one = _one_step(jax.devices()[:1], cfg)
  eight = _one_step(jax.devices(), cfg)
  flat1, tree1 = jax.tree.flatten(one)
  flat8, tree8 = jax.tree.flatten(eight)
  assert tree1 == tree8
  for a, b in zip(flat1, flat8):
    np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=2e-5, atol=1e-6)
  # The step did something: the loss is positive and the params moved from init.
  assert one[2]["loss"] > 0 and one[2]["grad_norm"] > 0


def test_per_device_batch_derivation():
  import pytest
  from decompgail_jax.errors import UserError
  assert mesh_lib.per_device_batch(64, 2, 8) == 4   # 64 / (2 x 8)
  with pytest.raises(UserError, match="global_batch=12"):
    mesh_lib.per_device_batch(12, 1, 8)


def test_host_init_state_is_deterministic_replicated_and_checked():
  import pytest
  cfg = toy.toy_bc_config()
  task = toy.make_task(cfg, DataSpec(host_batch=8))
  tx = optim.policy_optimizer(cfg.train)

  def host_init(shapes, seed):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: rng.normal(size=a.shape).astype(a.dtype), shapes)

  key = jax.random.key(3)
  s8 = state_lib.create_train_state(task.init_params, tx, key, mesh_lib.make_mesh(jax.devices()), host_init=host_init)
  s1 = state_lib.create_train_state(task.init_params, tx, key, mesh_lib.make_mesh(jax.devices()[:1]),
                                    host_init=host_init)
  other = state_lib.create_train_state(task.init_params, tx, jax.random.key(4), mesh_lib.make_mesh(jax.devices()[:1]),
                                       host_init=host_init)
  ref = state_lib.create_train_state(task.init_params, tx, key, mesh_lib.make_mesh(jax.devices()[:1]))
  for a, b, c in zip(jax.tree.leaves(s8.params), jax.tree.leaves(s1.params), jax.tree.leaves(other.params)):
    assert a.sharding.is_fully_replicated and len(a.sharding.device_set) == 8
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(b), np.asarray(c))  # the seed comes from the key
  # same loop key and optimizer-state layout as the jitted init
  np.testing.assert_array_equal(jax.random.key_data(s1.key), jax.random.key_data(ref.key))
  assert jax.tree.structure(s1.opt_state) == jax.tree.structure(ref.opt_state)
  with pytest.raises(ValueError, match="host_init"):
    state_lib.create_train_state(task.init_params, tx, key, mesh_lib.make_mesh(jax.devices()[:1]),
                                 host_init=lambda shapes, seed: {"w": np.zeros((2,), np.float32)})
