"""RL for DecompGAIL: rewards from discriminator scores, social rewards, GAE, PPO, gradient penalties."""
