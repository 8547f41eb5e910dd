"""Evaluation: rollouts of any policy, the paper's experiments, plots."""
