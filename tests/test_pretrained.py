"""The shipped BC policy restores by name, with the packaged vocabulary, and reproduces its card's loss."""
import json
import os

import jax
import ml_collections
import numpy as np
import pytest

from decompgail_jax import pretrained
from decompgail_jax.cli import ship_policy
from decompgail_jax.train import checkpointing
from decompgail_jax.train.smart_task import load_vocabulary

NAME = "bc_nano_synthetic"


@pytest.fixture(scope="module")
def card():
  with open(os.path.join(pretrained.path(NAME), "card.json")) as f:
    return json.load(f)


def test_names_resolve_and_unknown_names_fail():
  assert os.path.isdir(os.path.join(checkpointing.resolve_checkpoint(NAME), "checkpoints"))
  assert checkpointing.resolve_checkpoint("runs/some_workdir") == "runs/some_workdir"
  with pytest.raises(ValueError, match="unknown shipped policy"):
    pretrained.path("bc_nonexistent")
  with pytest.raises(FileNotFoundError, match="checkpoint directory not found"):  # a one-line CLI error
    checkpointing.restore_params("bc_nonexistent_folder_or_name")


def test_shipped_policy_restores_and_matches_its_card(card):
  config = ml_collections.ConfigDict(checkpointing.read_checkpoint_config(NAME))
  # The config names the packaged vocabulary, not a path of the machine that trained it.
  assert config.tokens.vocab_path.startswith(pretrained.PACKAGE_PREFIX)
  vocab = load_vocabulary(config.tokens)
  assert vocab.content_hash == card["vocab_hash"]
  steps, _ = checkpointing.list_steps(NAME)
  assert steps == [card["step"]]
  params = checkpointing.restore_params(NAME, "latest", vocab_hash=vocab.content_hash)
  assert checkpointing.count_params(params) == card["params"]
  assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))
  # A wrong vocabulary is refused.
  with pytest.raises(checkpointing.VocabularyMismatchError):
    checkpointing.restore_params(NAME, "latest", vocab_hash="0" * 16)
  # The loss on the card's fixed validation batch (regenerated synthetic scenes), within XLA-version noise.
  got = ship_policy.check_loss(config, params)
  want = card["check_batch"]
  assert got["num_tokens"] == want["num_tokens"]
  np.testing.assert_allclose(got["loss"], want["loss"], rtol=2e-4)
  np.testing.assert_allclose(got["accuracy"], want["accuracy"], atol=2.0 / want["num_tokens"])
