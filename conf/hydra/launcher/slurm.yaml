# Slurm through submitit (the launchers extra: pip install -e ".[launchers]"); one Slurm job per sweep job.
#   python train.py -m +case=A,B algo.lr=1e-4,3e-4 hydra/launcher=slurm hydra.launcher.partition=cpu
#   python train.py -m hydra/sweeper=score hydra/launcher=slurm 'algo.lr=interval(1e-4,3e-3)' hydra.sweeper.n_jobs=8
# Every field of the plugin's schema (hydra_plugins.hydra_submitit_launcher.config.SlurmQueueConf) can be
# overridden: hydra.launcher.account=..., hydra.launcher.qos=..., hydra.launcher.additional_parameters=...
defaults:
  - submitit_slurm

# Cores per job: the learner's `threads` plus one per collector worker (collector.workers) (commands/sweeps.py)
cpus_per_task: ${atc.cpus:${threads},${collector.workers}}
# One GPU where the run asks for one (device=cuda...), none otherwise
gpus_per_node: ${atc.gpus:${oc.select:device,cpu}}
tasks_per_node: 1
nodes: 1
mem_gb: 16            # a case-A run with 30 episodes side by side used 1.4 GB resident here; more for big sectors
# Slurm's wall-clock limit per job. Keep train.minutes below it (e.g. train.minutes=220): signal_delay_s (120 s)
# before the limit submitit stops the job, which then keeps only its last periodic checkpoints/last.pt
# (continue it with resume=...) and has no result.json.
timeout_min: 240
max_num_timeout: 0    # no automatic requeue: a requeued job would start over, not resume
array_parallelism: 64 # sweep jobs running at once
