"""Training of the learned components (datasets, loops, checkpoints, export, evaluation)."""
