# PPO: AlgoConfig in atc_torchrl/config.py (the paper's values unless marked "ours"; docs/reference/paper_results.yaml).
defaults:
  - base_algo
  - _self_
