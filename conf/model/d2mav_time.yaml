# D2MAV, intruders sorted by time to the intersection (the paper's baseline). ModelConfig in atc_torchrl/config.py
defaults:
  - base_model
  - _self_
name: d2mav_time
