"""Training of the learned models (forward models: ppuu.train.forward)."""
