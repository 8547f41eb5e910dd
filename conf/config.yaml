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
    # <job num>_<swept key=value,...>, e.g. 0_case=A,algo.lr=1e-4 (optuna samples rounded to 3 significant
    # digits); keys matching exclude_keys below, and those a sweep holds constant, are left out (docs/sweeps.md)
    subdir: ${atc.job_name:${hydra.job.num},${hydra.overrides.task},${hydra.job.config.override_dirname.exclude_keys}}
  job:
    chdir: false
    config:
      override_dirname:  # also ${hydra.job.override_dirname}'s (which matches exclude_keys exactly, not as patterns)
        kv_sep: "="
        item_sep: ","
        # fnmatch patterns of what does not change a run's results: noise in its name
        exclude_keys: [threads, collector.threads, collector.start_method, env.compile, "logger.*", "checkpoint.*",
                       "hydra.*"]
  callbacks:
    swept_names:  # overrides a sweep holds constant join exclude_keys: the names show the swept values
      _target_: atc_torchrl.commands.sweeps.SweptNames
    sweep_summary:  # summary.csv, summary.md, learning_curves.png in the sweep dir when a sweep ends
      _target_: atc_torchrl.commands.sweeps.SweepSummary
