"""Data settings for a real WOMD download (v1.2.x `scenario/` TFRecords).

Point it at the folder that holds the `training/`, `validation/` and `testing/` sub-folders of the
download's `scenario/` directory (the files are named like `training.tfrecord-00000-of-01000`):

  bin/preprocess --config configs/data_womd.py:/data/womd/uncompressed/scenario \
      --split validation --output cache/validation --workers 12

With the root given as the config argument, `--input` may be left out (it defaults to
`ROOT/SPLIT`); `--input GLOB` overrides it. The testing split has only 11 steps per scenario; it is
padded to 91 steps with invalid states.

The maxima are sized for WOMD (smart_catk.md 2.4 estimates 930-2920 map tokens per scene, mean
~1840); a scenario that overflows a metric maximum is skipped and named in manifest.json, and
the summary of `bin/preprocess` prints the largest counts seen so they can be raised.
"""
from decompgail_jax.data.config import womd_data_config


def get_config(arg=None):
  return womd_data_config(arg)
