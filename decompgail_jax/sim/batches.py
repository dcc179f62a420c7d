"""`map_batches`, now in `sim.driver`; this name stays while `train.gail.evaluate_policy` imports it from here."""
from decompgail_jax.sim.driver import map_batches

__all__ = ["map_batches"]
