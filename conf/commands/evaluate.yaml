# The evaluate command (python -m atc_torchrl evaluate): EvalConfig in atc_torchrl/commands/evaluate_config.py,
# plus Hydra's settings for this command (its own folder: train.py's groups, such as case/, are not its options).
defaults:
  - base_eval
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

hydra:
  run:
    dir: .
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
