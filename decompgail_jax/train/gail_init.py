"""GAIL set-up: shapes from the config, the initial state from a BC checkpoint, the abstract state."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from decompgail_jax.data import scene as scene_lib
from decompgail_jax.errors import UserError
from decompgail_jax.models import discriminator as disc_lib
from decompgail_jax.models.map_encoder import MapFeatures
from decompgail_jax.models.policy import SmartPolicy, agent_inputs, param_shapes
from decompgail_jax.models.policy_discriminator import init_from_policy
from decompgail_jax.tokens import agent as agent_tok
from decompgail_jax.tokens import map as map_tok
from decompgail_jax.train import checkpointing, mesh as mesh_lib
from decompgail_jax.train.gail_spec import GailSpec, GailState, init_state
from decompgail_jax.train.smart_task import load_vocabulary


def template_inputs(config: ml_collections.ConfigDict, table: agent_tok.VocabTable, hidden: int):
  """Inputs of one scene at the configured sizes, as shapes only (`jax.ShapeDtypeStruct` trees):
  (map tokens, MapFeatures, AgentInputs), for `eval_shape`-based inits. Traced, never run: run
  eagerly, tokenizing a zero scene costs ~180 small compiles."""
  def build():
    scene = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), scene_lib.abstract_scene(config.data))
    tokens = agent_tok.tokenize_scene(scene, table)
    mt = map_tok.map_tokens(scene, table.map_templates)
    M = mt.pos.shape[0]
    mf = MapFeatures(feat=jnp.zeros((M, hidden), jnp.float32), pos=mt.pos, theta=mt.theta, mask=mt.mask)
    return mt, mf, agent_inputs(tokens, table, scene.agent_shape)

  return jax.eval_shape(build)


def _check_like(got, want, where: str) -> None:
  """Same tree paths and shapes, else a one-line UserError naming the first difference."""
  g = {jax.tree_util.keystr(p): tuple(np.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(got)[0]}
  w = {jax.tree_util.keystr(p): tuple(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(want)[0]}
  for k in sorted(set(g) | set(w)):
    if g.get(k) != w.get(k):
      raise UserError(f"{where}: parameter {k} has shape {g.get(k)} but config.model wants {w.get(k)} "
                      f"(make config.model match the BC run's)")


def initial_state(config, spec: GailSpec, init: str | None, table, vocab_hash: str, mesh) -> tuple[GailState, Any]:
  """(state from the BC checkpoint `init` + a fresh discriminator, abstract state) on the mesh.

  With disc.backbone "policy" the discriminator's backbone starts as the BC policy's agent decoder."""
  model = SmartPolicy(spec.model)
  disc = disc_lib.make_discriminator(spec.disc, spec.model)
  mt, mf, inp = template_inputs(config, table, spec.model.hidden_dim)
  p_shapes = param_shapes(model, mt, inp)
  d_shapes = disc_lib.param_shapes(disc, mf, inp)
  key = jax.random.key(int(config.gail.seed))
  abstract = jax.eval_shape(lambda p, d, k: init_state(p, d, spec, k), p_shapes, d_shapes, key)
  rep = mesh_lib.replicated(mesh)
  abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=rep), abstract)
  if init is None:
    return None, abstract
  pparams = checkpointing.restore_params(init, config.gail.init_step, vocab_hash=vocab_hash)
  _check_like(pparams, p_shapes, f"{init}")
  dparams = disc_lib.init_params(disc, int(config.gail.seed), mf, inp)
  if spec.disc.backbone == "policy":  # PS-GAIL as the paper builds it: the BC policy's decoder + a new head
    dparams = init_from_policy(dparams, pparams)  # shapes agree: _check_like passed
  pparams, dparams = jax.device_put((pparams, dparams), rep)
  state = jax.jit(lambda p, d, k: init_state(p, d, spec, k), out_shardings=rep)(pparams, dparams, key)
  return state, abstract


def abstract_inputs(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh):
  """(GailSpec, the vocabulary table on the mesh, the abstract `GailState`) of a fine-tune's config, from
  the config alone (no data, no checkpoint): what `lower_stages` needs besides the batch."""
  spec = GailSpec.from_config(config)
  vocab = load_vocabulary(config.tokens)
  table = jax.device_put(agent_tok.vocab_table(vocab), mesh_lib.replicated(mesh))
  _, abstract = initial_state(config, spec, None, table, vocab.content_hash, mesh)
  return spec, table, abstract
