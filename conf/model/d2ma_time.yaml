# D2MA, the N first intruders by time to the intersection (the paper's baseline). ModelConfig in atc_torchrl/config.py
defaults:
  - base_model
  - _self_
name: d2ma_time
