"""resume_guard: which config changes a resume refuses, and the one line naming them."""
import ml_collections
import pytest

from decompgail_jax.errors import UserError
from decompgail_jax.train import checkpointing, resume_guard


def _cfg(**train):
  c = ml_collections.ConfigDict({"train": {"learning_rate": 1e-3, "num_steps": 10, "log_every": 5, "sizes": (1, 2)},
                                 "data": {"loader": {"read_threads": 2}, "max_agents": 32}})
  c.train.update(train)
  return c


def test_changes_are_listed_field_by_field_and_free_fields_ignored():
  stored = checkpointing.config_to_json(_cfg())
  cur = _cfg(learning_rate=5e-4, log_every=1)
  cur.data.loader.read_threads = 8
  cur.data.max_agents = 16
  free = ("train.log_every", "data.loader")
  assert resume_guard.config_changes(stored, cur, free) == [("data.max_agents", 32, 16),
                                                            ("train.learning_rate", 1e-3, 5e-4)]
  assert resume_guard.config_changes(stored, _cfg(), free) == []  # tuples survive the JSON round trip


def test_fields_the_checkpoint_predates_are_not_compared():
  stored = checkpointing.config_to_json(_cfg())
  del stored["train"]["num_steps"]
  cur = _cfg(num_steps=99)
  cur.train.new_field = 3
  assert resume_guard.config_changes(stored, cur, ()) == []


def test_check_resume_raises_one_line_unless_allowed():
  stored = checkpointing.config_to_json(_cfg())
  cur = _cfg(learning_rate=1.0, num_steps=1, sizes=(3,), extra=0)
  cur.data.max_agents, cur.data.loader.read_threads = 1, 1
  with pytest.raises(UserError) as e:
    resume_guard.check_resume(stored, cur, (), allow=False, where="runs/x")
  msg = str(e.value)
  assert "\n" not in msg and msg.startswith("runs/x: the checkpoint was trained with other settings")
  assert "data.loader.read_threads: 2 -> 1" in msg and "and 1 more" in msg and resume_guard.FLAG in msg
  lines = resume_guard.check_resume(stored, cur, (), allow=True, where="runs/x")
  assert len(lines) == 5 and "train.sizes: [1, 2] -> [3]" in lines
