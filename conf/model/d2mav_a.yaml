# D2MAV-A: attention over a variable number of intruders (the paper's widths). ModelConfig in atc_torchrl/config.py
defaults:
  - base_model
  - _self_
name: d2mav_a
