"""Training infrastructure: mesh, train state, optimizers, checkpointing, logging and BC pretraining."""
