# atc-torchrl: D2MAV-A training. Compose with groups, e.g.
#   python train.py +case=C collector.workers=30
#   python train.py -m +case=A,B algo.lr=1e-4,3e-4
defaults:
  - env: default
  - model: d2mav_a
  - algo: ppo
  - collector: default
  - logger: default
  - _self_

seed: 0
threads: 2            # learner's torch threads (set explicitly: MultiSyncCollector would lower it)
resume: null          # path to a checkpoint (.pt) to continue: counters, optimiser, RNG streams
init_from: null       # path to a checkpoint whose network weights start this run (transfer study)

train:                # stop at whichever budget comes first (null = no limit)
  episodes: 300
  iterations: null
  minutes: null
  eval_episodes: 50   # greedy evaluation episodes at the end (a seed stream training never uses); 0 = none

convergence:
  window: 150         # the paper's rolling window
  stop: false         # stop training at convergence

checkpoint:
  every: 10           # iterations between checkpoints/last.pt (best.pt on every new best rolling score)

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.case}_${model.name}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${env.case}_${model.name}  # .hydra/overrides.yaml inside lists the overrides
  job:
    chdir: false
