# D2MAV: LSTM over the intruders sorted by distance, closest last (the paper's baseline). ModelConfig in atc_torchrl/config.py
defaults:
  - base_model
  - _self_
name: d2mav
