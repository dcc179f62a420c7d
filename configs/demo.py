"""The demo study run by bin/demo (sizes for 2 CPU cores).

  bin/demo                 # full study (18-25 min on 2 CPU cores with a cold XLA cache, README)
  bin/demo --quick         # a first look (about 4 min on 2 cores with a cold XLA cache; slower when the machine is)
  bin/demo --config configs/demo.py:long   # the earlier, longer defaults: 150 BC updates, 20 iterations
  bin/demo --seeds 3       # fine-tunes repeated with 3 seeds, mean and std in the report
  bin/demo --config configs/demo.py:smoke workdir=/tmp/d data_root=/tmp/d/syn cache_root=/tmp/d/cache
                           # the smallest sizes: every stage and report section, a few iterations each
                           # (tests/test_demo_pipeline.py; the numbers mean nothing)

`get_config()` is the full study, `get_config("quick")` the quick one, `get_config("smoke")` the
test one; any field can be overridden on the command line, e.g. `bin/demo gail_iterations=40`.
"""
import ml_collections


def get_config(arg=None):
  if arg not in (None, "", "quick", "smoke", "long"):
    raise ValueError(f"unknown demo variant {arg!r} (choose from quick, smoke, long)")
  quick = arg == "quick"
  long = arg == "long"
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
  if quick:  # a first look needs 40 training and 2 validation scenes: smaller splits of their own
    c.data_root, c.cache_root = "data/synthetic_quick", "data/cache_quick"
    c.splits = ml_collections.ConfigDict({
        "train": {"num_scenarios": 64, "shards": 2},
        "val": {"num_scenarios": 8, "shards": 1},
        "test": {"num_scenarios": 4, "shards": 1},
    })
  c.workers = 2
  # Lighter scenes than WOMD's 128 tracks so that every stage fits 2 CPU cores: the 32 tracks nearest
  # the SDC are kept (bin/make_synthetic --max-tracks 32), and map pieces capped nearest the SDC.
  c.max_tracks = 32
  c.data_overrides = ["data.max_agents=32", "data.max_map_tokens=512"]
  # Overrides of the policy (config.model) for BC and every fine-tune alike, so the BC checkpoint restores.
  c.model_overrides = []
  # Evaluation: scenes of the validation split and rollouts per scene (WOSAC: 32).
  c.eval_scenes = 2 if quick else 16
  c.num_rollouts = 32
  c.top_k = 5  # the evaluation sampler: top-5 at temperature 1 (the shipped BC's, its MODEL_CARD says why)
  c.rollout_batch = 2  # scenes per rollout call
  # Rollout batches of an evaluation run this many at a time, in threads: one rollout program leaves
  # part of 2 CPU cores idle; 2 batches of 2 at once took 0.67 of the time of batches of 4 one after
  # another (bin/benchmark rollout_threads, README). 1: one after another.
  c.rollout_threads = 2
  # XLA optimisation level 0 for the demo's own evaluation rollouts: faster compiles.
  c.fast_compile = False
  # Threads compiling the evaluation rollouts and the fine-tunes' stages (the figures reuse those) in the
  # background while the study runs; 0: off, -1: 1 when JAX runs on an accelerator (whose host cores
  # idle while it trains), else 0. On 2 CPU cores the study's own programs keep both cores busy and
  # the background slowed BC as much as it saved later (README).
  c.compile_ahead = -1
  # The BC policy the fine-tunes start from: a shipped one by name (decompgail_jax.pretrained; its
  # recipe is configs/bc_shipped.py), or "" to BC-pretrain the nano preset here (bin/demo --retrain-bc,
  # and the smoke / long variants) with the bc_* settings below.
  c.bc_init = "" if long else "bc_nano_synthetic"
  # BC pretraining of the nano preset; bc_eval: a validation loss at the last update.
  c.bc_steps = 10 if quick else 150 if long else 120
  c.bc_batch = 2 if quick else 4
  c.bc_eval = not quick  # the report does not read it; --quick saves its compile
  c.bc_overrides = []  # more overrides of configs/bc_nano.py (its train section)
  # Fine-tunes: method name -> config file spec (relative to the repository root). The demo fine-tunes
  # DecompGAIL briefly; the comparison with PS-GAIL over seeds is the study's (docs/study/); the long
  # and smoke variants run all three.
  all_methods = {"DecompGAIL": "configs/decompgail.py", "PS-GAIL (all)": "configs/ps_gail.py:all",
                 "PS-GAIL (5)": "configs/ps_gail.py:k5"}
  c.methods = ml_collections.ConfigDict(all_methods if long or arg == "smoke" else {"DecompGAIL": all_methods["DecompGAIL"]})
  c.gail_batch = 2 if quick else 4
  # Optimised XLA for the iteration: level 0 (gail.fast_compile) compiles its three stages somewhat
  # faster but makes every iteration slower, a net loss on 2 CPU cores after a few iterations.
  # Training rollouts sample as the evaluation does (PPO's log-probs are that top-k distribution's); the
  # BC term tokenizes as the shipped BC was trained (noisy, k 16), and the discriminator learns first
  # and faster, as in configs/study.py (docs/study/diagnosis.md).
  c.gail_overrides = ["rollout.distribution=top_k", f"rollout.top_k={c.top_k}", f"eval_rollout.top_k={c.top_k}",
                     "gail.bc_token_noise_k=16", "gail.disc_steps=2", "gail.disc_optim.learning_rate=1e-3",
                     f"gail.disc_warmup_iterations={0 if quick else 4}"]
  # The discriminator's neighbour count applied at run time (disc.runtime_k): PS-GAIL (5) and PS-GAIL
  # (all) then share one compiled discriminator stage (one compile fewer; PS-GAIL (5) computes the
  # all-agents set, masked to its 5 nearest).
  c.disc_runtime_k = True
  c.gail_iterations = 2 if quick else 20 if long else 16
  # 0: no meta-metric during fine-tuning (Figure 3's right panel empty; --quick: its 2 iterations would
  # give one point, for another rollout and metrics compile)
  c.gail_eval_every = 0 if quick else 5 if long else 4
  c.gail_eval_scenes = 2 if quick else 4
  c.figure_scenes = 1 if quick else 2  # at most gail_batch: scored by the fine-tune's own stages, one batch
  if arg == "smoke":
    c.workdir = "runs/demo_smoke"
    c.splits = ml_collections.ConfigDict({
        "train": {"num_scenarios": 6, "shards": 1},
        "val": {"num_scenarios": 2, "shards": 1},
        "test": {"num_scenarios": 1, "shards": 1},
    })
    c.workers = 1
    c.max_tracks = 12
    c.data_overrides = ["data.max_agents=12", "data.max_map_tokens=64", "data.loader.read_threads=1",
                        "data.loader.device_prefetch=0"]
    c.model_overrides = ["model.num_agent_layers=1", "model.num_map_layers=1"]
    c.eval_scenes = 2
    c.num_rollouts = 2
    c.rollout_batch = 1  # two batches: the threaded path (parallel = 2) runs
    c.fast_compile = True
    c.compile_ahead = 1  # tests/test_demo_pipeline.py checks what it compiles
    c.bc_init = ""  # the smoke model is smaller than the shipped one
    c.bc_steps = 2
    c.bc_batch = 2
    c.bc_eval = False
    c.bc_overrides = ["train.tensorboard=False", "train.fast_compile=True"]
    c.gail_batch = 2
    # the recipe at test sizes, as configs/study.py:smoke's: the two smoke runs' fine-tunes compile the
    # same programs (the test suite's XLA cache then compiles them once)
    c.gail_overrides = c.gail_overrides + [
        "gail.disc_warmup_iterations=1", "gail.fast_compile=True", "gail.progress=False", "gail.tensorboard=False",
        "rollout.num_rollouts=1", "eval_rollout.num_rollouts=2", "disc.num_temporal_layers=1", "disc.num_map_layers=1",
        "disc.num_blocks=1"]
    c.gail_iterations = 2
    c.gail_eval_every = 0  # saves a rollout and a metrics compile (~40 s); Figure 3's right panel stays empty
    c.gail_eval_scenes = 2
    c.figure_scenes = 1
  return c
