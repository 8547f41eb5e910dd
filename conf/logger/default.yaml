# Loggers: LoggerConfig in atc_torchrl/config.py. CSV always; W&B offline by default (logger.wandb.mode=online).
defaults:
  - base_logger
  - _self_
