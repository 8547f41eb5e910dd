csv: true
tensorboard: false
wandb:
  enabled: true
  mode: offline         # online: needs `wandb login`; falls back to offline with a message
  project: atc-torchrl
