# D2MA: the N closest intruders, concatenated (the paper's baseline). ModelConfig in atc_torchrl/config.py
defaults:
  - base_model
  - _self_
name: d2ma
