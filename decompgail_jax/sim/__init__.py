"""Closed-loop simulation: token sampling and the jit-able, device-sharded rollout engine."""
