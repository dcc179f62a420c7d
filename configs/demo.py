"""The demo study run by bin/demo (sizes for 2 CPU cores).

  bin/demo                 # full study (about 25 min on 2 cores)
  bin/demo --quick         # a first look (about 5 min)
  bin/demo --seeds 3       # fine-tunes repeated with 3 seeds, mean and std in the report

`get_config()` is the full study, `get_config("quick")` the quick one; any field can be overridden
on the command line, e.g. `bin/demo gail.iterations=40`.
"""
import ml_collections


def get_config(arg=None):
  quick = arg == "quick"
  c = ml_collections.ConfigDict()
  c.workdir = "runs/demo"
  c.data_root = "data/synthetic"
  c.cache_root = "data/cache"
  c.seed = 0
  c.num_seeds = 1
  # Synthetic splits (generated once into data/synthetic/, reused afterwards).
  c.splits = ml_collections.ConfigDict({
      "train": {"num_scenarios": 400, "shards": 4},
      "val": {"num_scenarios": 32, "shards": 1},
      "test": {"num_scenarios": 16, "shards": 1},
  })
  c.workers = 2
  # Lighter scenes than WOMD's 128 tracks so that every stage fits 2 CPU cores: the 32 tracks nearest
  # the SDC are kept (bin/make_synthetic --max-tracks 32), and map pieces capped nearest the SDC.
  c.max_tracks = 32
  c.data_overrides = ["data.max_agents=32", "data.max_map_tokens=512"]
  # Evaluation: scenes of the validation split and rollouts per scene (WOSAC: 32).
  c.eval_scenes = 4 if quick else 16
  c.num_rollouts = 32
  c.rollout_batch = 4
  # BC pretraining of the nano preset.
  c.bc_steps = 20 if quick else 150
  c.bc_batch = 4
  # Fine-tunes: method name -> config file spec (relative to the repository root).
  c.methods = ml_collections.ConfigDict({
      "DecompGAIL": "configs/decompgail.py",
      "PS-GAIL (all)": "configs/ps_gail.py:all",
      "PS-GAIL (5)": "configs/ps_gail.py:k5",
  })
  c.gail_batch = 4
  # XLA optimisation level 0 for the iteration: on CPU it halves compile time for a small runtime cost.
  c.gail_overrides = ["gail.fast_compile=True"]
  c.gail_iterations = 3 if quick else 20
  c.gail_eval_every = 3 if quick else 5
  c.gail_eval_scenes = 2 if quick else 4
  c.figure_scenes = 2
  return c
