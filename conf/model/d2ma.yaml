# baseline of the paper (atc_torchrl/models/baselines.py)
name: d2ma
enc_dim: 128
hidden_dim: 256
