# baseline of the paper (atc_torchrl/models/baselines.py)
name: d2mav_time
enc_dim: 128
hidden_dim: 256
