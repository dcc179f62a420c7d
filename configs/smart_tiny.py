"""SMART-tiny policy on the synthetic world: model preset "tiny" and the reference token settings.

Run: bin/model_summary --config configs/smart_tiny.py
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
