# D2MAV-A: attention over a variable number of intruders (the paper's widths)
name: d2mav_a
enc_dim: 128
hidden_dim: 256
