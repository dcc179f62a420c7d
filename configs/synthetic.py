"""The default synthetic WOMD datasets that bin/demo generates into data/synthetic/.

  bin/make_synthetic --output data/synthetic --split train --num-scenarios 400 --shards 4 --seed 0

`get_config()` gives the split sizes and shards; `get_config("tiny")` a few scenarios per split for
tests. Sizes are kept modest so the demo generates everything in about a minute on 2 cores.
"""
import ml_collections


def get_config(arg=None):
  c = ml_collections.ConfigDict()
  c.output = "data/synthetic"
  c.seed = 0
  tiny = arg == "tiny"
  c.splits = ml_collections.ConfigDict({
      "train": {"num_scenarios": 8 if tiny else 400, "shards": 2 if tiny else 4},
      "val": {"num_scenarios": 4 if tiny else 32, "shards": 1},
      "test": {"num_scenarios": 4 if tiny else 16, "shards": 1},
  })
  c.workers = 2
  return c
