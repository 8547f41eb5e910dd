# Optuna over the run's final 150-episode rolling score (needs the optuna extra: pip install -e ".[optuna]").
#   python train.py -m hydra/sweeper=score 'algo.lr=interval(1e-5,1e-3)' hydra.sweeper.n_trials=20
defaults:
  - optuna
direction: maximize
study_name: atc-torchrl
n_trials: 20
n_jobs: 1
sampler:
  seed: 0  # the same trials when the sweep is run again (optuna TPE; hydra.sweeper.sampler.seed=null: fresh ones)
