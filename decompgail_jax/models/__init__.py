"""The SMART policy in Flax Linen: layers, map encoder, agent decoder, policy, presets."""
