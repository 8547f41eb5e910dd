"""Training: PPO with TorchRL's collectors, GAE and ClipPPOLoss; checkpoints; convergence tracking."""
