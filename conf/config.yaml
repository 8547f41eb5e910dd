# atc-torchrl: D2MAV-A training. Every field, its type, default and meaning is in the schemas of
# atc_torchrl/config.py (and atc_torchrl/envs/config.py for env); these files only choose among them.
#   python train.py +case=C collector.workers=30
#   python train.py -m +case=A,B algo.lr=1e-4,3e-4
#   python train.py train.episodes=2000 algo.lr=3e-4 resume=runs/.../checkpoints/last.pt
defaults:
  - base_config
  - env: default
  - model: d2mav_a
  - collector: default
  - algo: ppo            # after collector: algo=paper also sets how episodes are collected
  - logger: default
  - _self_
  - override hydra/job_logging: none   # the run's own log goes to <run dir>/train.log (atc_torchrl/utils/report.py)

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.case}_${model.name}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${env.case}_${model.name}  # .hydra/overrides.yaml inside lists the overrides
  job:
    chdir: false
