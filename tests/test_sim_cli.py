"""bin/rollout end to end on raw synthetic WOMD TFRecords: .npz of every sim agent, one-line errors."""
from __future__ import annotations

import numpy as np
import pytest

from decompgail_jax.cli import rollout as cli
from decompgail_jax.data import tfrecord
from decompgail_jax.data.scenario import parse_scenario
from decompgail_jax.data.synthetic.generate import generate_scenario
from decompgail_jax.errors import UserError
from decompgail_jax.submission import load_rollouts_npz, sim_agent_ids_of, validate_rollouts

CONFIG = '''
import ml_collections
from decompgail_jax.data.config import default_data_config
from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import tokens_config

def get_config(arg=None):
  c = ml_collections.ConfigDict()
  c.model = model_config("nano")
  c.model.update(vocab_size=64, num_agent_layers=2, num_map_layers=1, num_freq_bands=8)
  c.tokens = tokens_config()
  c.tokens.vocab_size = 64
  c.data = default_data_config()
  c.data.max_map_tokens = 256
  return c
'''


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
  d = tmp_path_factory.mktemp("rollout_cli")
  recs = [generate_scenario(3, i, "val") for i in range(2)]
  tfrecord.write_tfrecord(d / "val.tfrecord-00000-of-00001", recs)
  (d / "cfg.py").write_text(CONFIG)
  return d, [parse_scenario(r) for r in recs]


def test_rollout_cli_writes_valid_npz(inputs):
  d, scenarios = inputs
  out = d / "rollouts.npz"
  rc = cli.main(["--config", str(d / "cfg.py"), "--random-init", "--scenarios", str(d / "val.tfrecord-*"),
                 "--num-rollouts", "2", "--output", str(out), "--batch-size", "8", "--no-progress",
                 "--agent-buckets", "32,64", "--fast-compile"])
  assert rc == 0
  r = load_rollouts_npz(str(out))
  want = {sc.scenario_id: sim_agent_ids_of(sc) for sc in scenarios}
  validate_rollouts(r, want, n_rollouts=2)  # every sim agent, finite, nothing else
  assert list(r["scenario_id"]) == [sc.scenario_id for sc in scenarios]
  assert r["x"].shape[:2] == (2, 2) and r["x"].shape[3] == 80
  # z held at the logged current-step z; x at step 11 within a few metres of the log at step 10
  for i, sc in enumerate(scenarios):
    for a, oid in enumerate(r["object_id"][i]):
      if oid < 0:
        continue
      k = int(np.nonzero(sc.tracks.object_id == oid)[0][0])
      np.testing.assert_allclose(r["z"][i, :, a], np.float32(sc.tracks.z[k, 10]), rtol=1e-6)
      assert np.abs(r["x"][i, :, a, 0] - sc.tracks.x[k, 10]).max() < 5.0


def test_rollout_cli_one_line_errors(inputs, tmp_path):
  d, _ = inputs
  with pytest.raises(FileNotFoundError, match="no scenario file matches"):
    cli.main(["--config", str(d / "cfg.py"), "--random-init", "--scenarios", str(tmp_path / "none-*"),
              "--output", str(tmp_path / "o.npz")])
  with pytest.raises(UserError, match="--output"):
    cli.main(["--config", str(d / "cfg.py"), "--random-init", "--scenarios", str(d / "val.tfrecord-*"),
              "--output", str(tmp_path / "o.csv")])
  with pytest.raises(UserError, match="32 rollouts"):
    cli.main(["--config", str(d / "cfg.py"), "--random-init", "--scenarios", str(d / "val.tfrecord-*"),
              "--num-rollouts", "4", "--output", str(tmp_path / "o.tar.gz")])
  with pytest.raises(UserError, match="needs --random-init"):
    cli.main(["--config", str(d / "cfg.py"), "--scenarios", str(d / "val.tfrecord-*"), "--output", str(tmp_path / "o.npz")])


def test_rollout_cli_threads_same_output(tmp_path):
  """Batches in flight at once (--threads 2) give the rollouts of one at a time, in input order."""
  import jax
  recs = [generate_scenario(5, i, "val") for i in range(jax.device_count() + 1)]  # two batches
  tfrecord.write_tfrecord(tmp_path / "val.tfrecord-00000-of-00001", recs)
  (tmp_path / "cfg.py").write_text(CONFIG)
  outs = {}
  for threads in (1, 2):
    outs[threads] = tmp_path / f"t{threads}.npz"
    assert cli.main(["--config", str(tmp_path / "cfg.py"), "--random-init", "--scenarios",
                     str(tmp_path / "val.tfrecord-*"), "--num-rollouts", "1", "--output", str(outs[threads]),
                     "--no-progress", "--agent-buckets", "32,64", "--fast-compile", "--threads", str(threads),
                     # small: two batches of 8 scenes (the fake device count) run at XLA level 0
                     "--set", "model.num_agent_layers=1", "data.max_map_tokens=64"]) == 0
  a, b = load_rollouts_npz(str(outs[1])), load_rollouts_npz(str(outs[2]))
  assert list(a["scenario_id"]) == list(b["scenario_id"]) == [parse_scenario(r).scenario_id for r in recs]
  for k in ("x", "y", "z", "heading", "object_id"):
    np.testing.assert_array_equal(a[k], b[k])
  with pytest.raises(UserError, match="--threads"):
    cli.main(["--config", str(tmp_path / "cfg.py"), "--random-init", "--scenarios", str(tmp_path / "val.tfrecord-*"),
              "--output", str(tmp_path / "o.npz"), "--threads", "-1"])
