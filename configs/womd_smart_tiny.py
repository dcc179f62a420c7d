"""SMART-tiny on real WOMD, the paper's backbone (CAT-K `smart.yaml`, smart_catk.md 6.4):
hidden 128, 8 x 16 heads, 64 Fourier bands, 3 map layers, 6 agent blocks, 2048 tokens per type
(k-disks, tolerance 0.05 m, seed 2), BC dropout 0.1 (the paper fine-tunes with 0).

Run: bin/model_summary --config configs/womd_smart_tiny.py
"""
import ml_collections

from decompgail_jax.models.presets import model_config
from decompgail_jax.tokens.config import tokens_config


def get_config(arg=None):
  del arg
  c = ml_collections.ConfigDict()
  c.tokens = tokens_config()
  c.model = model_config("tiny")
  c.model.vocab_size = c.tokens.vocab_size
  return c
