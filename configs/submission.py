"""WOSAC sim-agents submission metadata (wosac.md section 13), read by bin/export_submission.

  bin/export_submission --rollouts test_rollouts.npz --scenarios '/data/womd/scenario/testing/*' \
      --output submission.tar.gz --checkpoint runs/decompgail --config configs/submission.py \
      --set account_name=me@example.com

`num_model_parameters` is not set here: it is counted from `--checkpoint`'s params or given with
`--num-params N`. The leaderboard keeps only the latest result per account and `unique_method_name`.
Empty `account_name` / `affiliation` are refused at export time: fill them in (or override with --set).
"""
import ml_collections


def get_config(arg=None):
  c = ml_collections.ConfigDict()
  c.account_name = ""  # the e-mail registered at waymo.com/open
  c.unique_method_name = "DecompGAIL-JAX"
  c.authors = ["DecompGAIL-JAX authors"]
  c.affiliation = ""
  c.description = ("SMART/CAT-K style next-token traffic policy fine-tuned with decomposed multi-agent GAIL "
                   "(DecompGAIL), reimplemented in JAX/Flax; closed-loop autoregressive rollouts at 10 Hz.")
  c.method_link = ""
  c.uses_lidar_data = False
  c.uses_camera_data = False
  c.uses_public_model_pretraining = False
  c.public_model_names = []
  c.acknowledge_complies_with_closed_loop_requirement = True
  c.scenarios_per_shard = 100  # ~2 MB per 50-agent scenario: keeps every shard far below the 2 GB proto limit
  return c
