"""bin/eval_policy on a tiny BC checkpoint: one JSON per step, reused when it matches, one-line errors."""
import json
import os

import numpy as np
import pytest

from decompgail_jax.cli import eval_policy, ship_policy
from decompgail_jax.errors import UserError
from test_gail_train import world  # noqa: F401  (the tiny cache and BC checkpoint)


def test_eval_policy_writes_reuses_and_refuses(world, tmp_path, capsys):  # noqa: F811
  out = tmp_path / "cl"
  manifest = world["root"] / "validation" / "manifest.json"  # the tiny cache has none: the ids it would hold
  if not manifest.exists():
    manifest.write_text(json.dumps({"scenario_ids": ["val-a", "val-b"],
                                    "shards": [{"output": "s0.arrayrecord", "done": True, "scenarios": 2}]}))
  args = ["--checkpoint", world["bc"], "--cache", str(world["root"] / "validation"), "--steps", "all",
          "--num-scenes", "2", "--num-rollouts", "2", "--top-k", "8", "--batch", "2", "--threads", "1",
          "--out", str(out)]
  assert eval_policy.main(args) == 0
  res = json.loads((out / "step_3.json").read_text())
  b = res["buckets"]
  assert 0.0 < b["realism_meta_metric"] < 1.0 and np.isfinite(b["min_ade"])
  assert res["demo"]["step"] == 3 and res["demo"]["num_rollouts"] == 2 and res["demo"]["top_k"] == 8
  assert res["demo"]["scenario_ids"] == ["val-a", "val-b"]
  table = capsys.readouterr().out.strip().splitlines()
  assert table[0].split()[:2] == ["run", "realism_meta_metric"] and table[1].split()[:2] == ["step", "3"]
  # A second run with the same request reuses the JSON; another request (temperature) redoes it.
  mtime = os.stat(out / "step_3.json").st_mtime_ns
  assert eval_policy.main(args) == 0
  assert os.stat(out / "step_3.json").st_mtime_ns == mtime
  assert eval_policy.main(args + ["--temperature", "0.5"]) == 0
  assert json.loads((out / "step_3.json").read_text())["demo"]["temperature"] == 0.5
  # --baselines: the four baselines on the same scenes, log replay exact.
  assert eval_policy.main(args + ["--baselines"]) == 0
  log = json.loads((out / "baseline_log_replay.json").read_text())["buckets"]
  assert log["min_ade"] == 0.0 and log["realism_meta_metric"] > b["realism_meta_metric"]
  assert {p.name for p in out.glob("baseline_*.json")} == {f"baseline_{k}.json" for k in
                                                           ("log_replay", "tokenized_log", "stand_still", "constant_velocity")}
  with pytest.raises(UserError, match=r"steps \[7\] not found"):
    eval_policy.main(args[:5] + ["7"] + args[6:])
  with pytest.raises(UserError, match="fewer than --num-scenes"):
    eval_policy.main(args[:7] + ["5"] + args[8:])
  with pytest.raises(UserError, match="comma list"):
    eval_policy.main(args[:5] + ["first"] + args[6:])


def test_ship_policy_refuses_unknown_names(world, tmp_path):  # noqa: F811
  with pytest.raises(UserError, match="pretrained.NAMES"):
    ship_policy.main(["--workdir", world["bc"], "--name", "not_a_shipped_name", "--eval", str(tmp_path)])
