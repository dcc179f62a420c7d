"""bin/import_catk: a CAT-K state dict and token files -> a workdir our commands restore.

The state dict is the parity fixture's random CAT-K SMART-nano (tools/catk_fixtures.random_state_dict,
as an .npz: the project's environment has no torch); the token files are our vocabulary written as
CAT-K boxes and our arc map templates written as a CAT-K map token file."""
import importlib.util
import json
import pickle
import sys

import flax
import ml_collections
import numpy as np
import pytest

import catk_fixture
from decompgail_jax.cli import import_catk
from decompgail_jax.errors import UserError
from decompgail_jax.models import catk_weights as cw
from decompgail_jax.tokens.map_templates import arc_templates
from decompgail_jax.tokens.vocab import load_vocab, vocab_from_catk_boxes
from decompgail_jax.train import checkpointing

SMALL = ["data.max_agents=8", "data.max_map_tokens=64"]  # scene sizes only set the init's shapes


@pytest.fixture(scope="module")
def catk_files(tmp_path_factory):
  tool, root = catk_fixture.tool(), tmp_path_factory.mktemp("catk")
  z = catk_fixture.load()
  decoder, shapes = str(z["model_config"]), json.loads(str(z["model_param_shapes"]))
  sd = tool.random_state_dict(shapes, 0)
  np.savez(root / "sd.npz", **{import_catk.DECODER_KEY: np.str_(decoder)}, **{f"encoder.{k}": v for k, v in sd.items()})
  tokens = root / "tokens"
  tokens.mkdir()
  with open(tokens / import_catk.AGENT_TOKENS, "wb") as f:
    pickle.dump({"token_all": tool.our_vocab_token_all(tool.OUR_VOCAB)}, f)
  tool.write_map_templates(tokens / import_catk.MAP_TOKENS)
  return root, sd, json.loads(decoder)


def test_catk_boxes_convert_back_to_our_vocabulary():
  tool = catk_fixture.tool()
  ours = load_vocab(str(tool.OUR_VOCAB))
  back = vocab_from_catk_boxes(tool.our_vocab_token_all(tool.OUR_VOCAB), arc_templates())
  np.testing.assert_allclose(back.traj[..., :2], ours.traj[..., :2], atol=2e-5)
  np.testing.assert_allclose(np.angle(np.exp(1j * (back.traj[..., 2] - ours.traj[..., 2]))), 0.0, atol=2e-5)
  np.testing.assert_allclose(back.box_size, ours.box_size, rtol=1e-5)
  with pytest.raises(UserError, match="'cyc' missing"):
    vocab_from_catk_boxes({"veh": np.zeros((4, 6, 4, 2)), "ped": np.zeros((4, 6, 4, 2))})


def test_import_writes_a_workdir_that_restores(catk_files, tmp_path):
  root, sd, decoder = catk_files
  out = tmp_path / "imported"
  summary = import_catk.import_checkpoint(str(root / "sd.npz"), str(root / "tokens"), str(out), "configs/bc_nano.py",
                                          overrides=SMALL)
  config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(str(out)))
  assert (config.model.map_tokens, config.model.motion_feature) == ("templates", "catk")
  assert (config.model.hidden_dim, config.model.num_agent_layers, config.model.time_window) == (64, 4, 4)
  vocab = load_vocab(config.tokens.vocab_path)
  assert vocab.content_hash == summary["vocab_hash"] and vocab.map_templates.shape == (1024, 11, 2)
  params = checkpointing.restore_params(str(out), "latest", vocab_hash=vocab.content_hash)
  flat = flax.traverse_util.flatten_dict(params)
  # every CAT-K tensor is in place (spot checks across the tree, including a stacked decoder block)
  np.testing.assert_array_equal(flat[("agent_decoder", "type_emb", "embedding")], sd["agent_encoder.type_a_emb.weight"])
  np.testing.assert_array_equal(flat[("map_encoder", "map_attn_1", "q", "kernel")], sd["map_encoder.pt2pt_layers.1.to_q.weight"].T)
  np.testing.assert_array_equal(flat[("agent_decoder", "blocks", "map_agent_attn", "ln_src", "scale")][2],
                                sd["agent_encoder.pt2a_attn_layers.2.attn_prenorm_x_src.weight"])
  n_catk = sum(v.size for v in sd.values()) - sum(sd[a].size for a, _ in cw._aliases(cw.catk_model_config(decoder)))
  head = sum(v.size for k, v in flat.items() if k[:2] == cw.OURS_ONLY)
  assert summary["params"] == checkpointing.count_params(params) == n_catk + head

  # --model-from-init: a fine-tune config takes the imported architecture and vocabulary, keeps its runtime fields
  from decompgail_jax.cli.common import RUNTIME_MODEL_FIELDS, model_from_checkpoint
  from decompgail_jax.configlib import load_config
  gail = load_config("configs/decompgail.py", ["model.dropout=0.0"])
  model_from_checkpoint(gail, str(out))
  assert gail.model.map_tokens == "templates" and gail.model.num_map_layers == 2 and gail.model.dropout == 0.0
  assert gail.tokens.vocab_path == config.tokens.vocab_path
  assert {k: gail.model[k] for k in config.model if k not in RUNTIME_MODEL_FIELDS} == \
      {k: config.model[k] for k in config.model if k not in RUNTIME_MODEL_FIELDS}


def test_import_errors_are_one_line(catk_files, tmp_path, capsys):
  root, _, _ = catk_files
  argv = ["--catk-tokens", str(root / "tokens"), "--workdir", str(tmp_path / "w"), "--config", "configs/bc_nano.py"]

  def fails(args, pattern):
    with pytest.raises(SystemExit) as e:
      import_catk.run(import_catk.main, args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and pattern in err, err
  fails(["--checkpoint", str(root / "missing.ckpt"), *argv], "missing.ckpt: checkpoint not found")
  fails(["--checkpoint", str(root / "sd.npz"), "--agent-tokens", "nope.pkl", *argv], "nope.pkl: CAT-K agent token file not found")
  np.savez(tmp_path / "nodec.npz", x=np.zeros(2))
  fails(["--checkpoint", str(tmp_path / "nodec.npz"), *argv], "'__decoder_config__' missing")
  from decompgail_jax.cli import train_gail
  with pytest.raises(SystemExit):
    import_catk.run(train_gail.main, ["--config", "configs/decompgail.py", "--workdir", str(tmp_path / "g"),
                                      "--model-from-init"])
  assert "--model-from-init needs --init" in capsys.readouterr().err
  # A Lightning .ckpt is read by CAT-K's environment (tools/catk_ckpt_to_npz.py), never by this one.
  (tmp_path / "a.ckpt").write_bytes(b"\0")
  fails(["--checkpoint", str(tmp_path / "a.ckpt"), *argv], "a.ckpt: a CAT-K Lightning checkpoint is read by CAT-K's own "
        "environment (torch): pass --catk-python")
  fails(["--checkpoint", str(tmp_path / "a.ckpt"), "--catk-python", str(tmp_path / "nope"), *argv],
        f"--catk-python {tmp_path / 'nope'}: cannot run it")
  if importlib.util.find_spec("torch") is None:  # the tool's own one-line error comes through
    fails(["--checkpoint", str(tmp_path / "a.ckpt"), "--catk-python", sys.executable, *argv],
          "catk_ckpt_to_npz.py under " + sys.executable + " failed: catk_ckpt_to_npz: error: " + str(tmp_path / "a.ckpt")
          + ": reading a CAT-K Lightning checkpoint needs torch")


def test_the_converter_tool_output_is_read_with_its_step_and_token_file(catk_files, tmp_path):
  """The .npz tools/catk_ckpt_to_npz.py writes (what a .ckpt becomes): its step and agent token file."""
  root, _, _ = catk_files
  with np.load(root / "sd.npz") as z:
    arrays = dict(z)
  np.savez(tmp_path / "conv.npz", **arrays, __agent_token_file__=np.str_("agent_vocab_555_s2.pkl"),
           __step__=np.int64(4321))
  sd, decoder, agent_file, step = import_catk.read_catk_checkpoint(str(tmp_path / "conv.npz"))
  assert (agent_file, step) == ("agent_vocab_555_s2.pkl", 4321)
  assert set(sd) == set(arrays) - {import_catk.DECODER_KEY} and all(k.startswith("encoder.") for k in sd)
  assert decoder == json.loads(str(arrays[import_catk.DECODER_KEY]))
  assert import_catk.read_catk_checkpoint(str(root / "sd.npz"))[2:] == (None, 0)  # a hand-made .npz: neither
