"""The study of issue 21 (bin/study): from the shipped BC, DecompGAIL, PS-GAIL (5) and PS-GAIL (all)
over 3 seeds and the Table 2 ablations over 1, each fine-tuned `gail_iterations` iterations, CAT-K's
closed-loop SFT (`clsft_steps` updates) and DecompGAIL fine-tuned from it (the paper's setting) over
3 seeds, all evaluated on the same 32 validation scenes x 32 rollouts as BC and the baselines.

  bin/study                         # runs what is not done yet, one run at a time (hours; resumable)
  bin/study --commit                # ... and commits each finished run's results under docs/study/
  bin/study --report-only           # docs/study/README.md from the committed results alone
  bin/study --config configs/study.py:smoke workdir=/tmp/s out_dir=/tmp/s/docs data_root=/tmp/s/syn cache_root=/tmp/s/cache

Runs go seed by seed over the main methods (the claims against BC and PS-GAIL need those first), then
the ablations. The data are the demo's splits (the shipped
BC's validation scenes: configs/bc_shipped.py).
"""
import ml_collections


def get_config(arg=None):
  if arg not in (None, "", "smoke"):
    raise ValueError(f"unknown study variant {arg!r} (choose from smoke)")
  smoke = arg == "smoke"
  c = ml_collections.ConfigDict()
  c.workdir = "runs/study"         # checkpoints and full logs (not committed)
  c.out_dir = "docs/study"         # per-run results, figures and the report (committed)
  c.data_root = "data/synthetic"
  c.cache_root = "data/cache"
  c.seed = 0
  c.splits = ml_collections.ConfigDict({
      "train": {"num_scenarios": 400, "shards": 4},
      "val": {"num_scenarios": 32, "shards": 1},
      "test": {"num_scenarios": 16, "shards": 1},
  })
  c.workers = 2
  c.max_tracks = 32
  c.data_overrides = ["data.max_agents=32", "data.max_map_tokens=512"]
  c.model_overrides = []
  c.bc_init = "bc_nano_synthetic"
  c.bc_steps, c.bc_batch, c.bc_eval, c.bc_overrides = 120, 4, False, []  # only where bc_init is ""
  # Evaluation: every row on the same scenes, rollouts and sampler.
  c.eval_scenes = 32
  c.num_rollouts = 32
  c.eval_seeds = [17, 18, 19]      # BC and the baselines' rollout seeds: BC's evaluation noise
  c.top_k = 5                      # the evaluation sampler (BC's best on the validation curve; MODEL_CARD)
  c.rollout_batch = 2
  c.rollout_threads = 2
  c.fast_compile = False
  # Fine-tunes. methods: name -> config spec; seeds per method.
  main = {"DecompGAIL": "configs/decompgail.py", "PS-GAIL (5)": "configs/ps_gail.py:k5",
          "PS-GAIL (all)": "configs/ps_gail.py:all", "CAT-K CLSFT": "configs/clsft.py",
          "DecompGAIL (CLSFT init)": "configs/decompgail.py"}
  ablations = {"w/o scene": "configs/decompgail.py:no_scene", "w/o interaction": "configs/decompgail.py:no_interaction",
               "mean interaction": "configs/decompgail.py:mean_interaction",
               "w/o social": "configs/decompgail.py:no_social", "mean social": "configs/decompgail.py:mean_social"}
  c.methods = ml_collections.ConfigDict({**main, **ablations})
  c.main_methods = list(main)
  c.ablations = list(ablations)
  c.main_seeds = [0, 1, 2]
  c.ablation_seeds = [0]
  # CAT-K's closed-loop SFT runs as bin/train_clsft (a BC-trainer run: no discriminator curves); 150
  # updates of batch 4 (docs/study/diagnosis.md: updates 100 and 150 scored alike).
  c.clsft_methods = ["CAT-K CLSFT"]
  c.clsft_steps = 150
  c.clsft_eval_every = 50
  c.clsft_overrides = []
  # A method that starts from another method's final policy (same seed) instead of the shipped BC.
  c.init_from = ml_collections.ConfigDict({"DecompGAIL (CLSFT init)": "CAT-K CLSFT"})
  c.gail_batch = 4
  c.gail_iterations = 100          # 20 discriminator warm-up iterations, then 80 that train the policy too
  c.gail_eval_every = 10           # the curves: meta-metric and collisions during fine-tuning
  c.gail_eval_scenes = 8
  c.disc_runtime_k = True
  # Training rollouts sample as the evaluation does (top-k, renormalised; PPO's log-probs are that
  # distribution's), the curves use the evaluation sampler too, and the BC term tokenizes as the shipped
  # BC was trained (noisy, k 16): without it the term pulls the policy back to plain teacher forcing
  # (docs/study/diagnosis.md). The discriminator learns first and faster (warm-up, lr 1e-3, 2 steps
  # per iteration): at the paper's settings its scores still separated expert from policy by ~0.01 after 24
  # iterations of 4 scenes, a reward PPO cannot learn from.
  c.gail_overrides = ["rollout.distribution=top_k", f"rollout.top_k={c.top_k}", f"eval_rollout.top_k={c.top_k}",
                     "gail.bc_token_noise_k=16", "gail.disc_warmup_iterations=20", "gail.disc_steps=2",
                     "gail.disc_optim.learning_rate=1e-3"]
  c.figure_scenes = 2
  if smoke:
    c.workdir = "runs/study_smoke"
    c.out_dir = "runs/study_smoke/docs"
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
    c.bc_init = ""                 # BC trained by the smoke run itself (2 updates)
    c.bc_steps, c.bc_batch = 2, 2
    c.bc_overrides = ["train.tensorboard=False", "train.fast_compile=True"]
    c.eval_scenes = 2
    c.num_rollouts = 2
    c.eval_seeds = [17, 18]
    c.rollout_batch = 1
    c.rollout_threads = 1
    c.fast_compile = True
    c.methods = ml_collections.ConfigDict({m: {**main, **ablations}[m] for m in (
        "DecompGAIL", "PS-GAIL (5)", "CAT-K CLSFT", "DecompGAIL (CLSFT init)", "w/o social")})
    c.main_methods = ["DecompGAIL", "PS-GAIL (5)"]
    c.ablations = ["w/o social"]
    c.main_seeds = [0, 1]
    c.gail_batch = 2
    c.clsft_steps = 2
    c.clsft_eval_every = 2
    c.clsft_overrides = ["train.global_batch=2", "train.eval_max_batches=1", "train.tensorboard=False",
                         "train.fast_compile=True", "train.progress=False"]
    c.gail_iterations = 2
    c.gail_eval_every = 1
    c.gail_eval_scenes = 1
    c.gail_overrides = c.gail_overrides + [
        "gail.disc_warmup_iterations=1", "gail.fast_compile=True", "gail.progress=False", "gail.tensorboard=False", "rollout.num_rollouts=1",
        "eval_rollout.num_rollouts=2", "disc.num_temporal_layers=1", "disc.num_map_layers=1", "disc.num_blocks=1"]
    c.figure_scenes = 1
  return c
