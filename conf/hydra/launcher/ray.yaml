# Ray (hydra-ray-launcher, NOT in the launchers extra: it pins cloudpickle<3 and would downgrade the venv's
# cloudpickle 3.x; install it in its own venv: pip install hydra-ray-launcher==1.2.2; docs/sweeps.md).
# Each sweep job is one Ray task; the jobs run in parallel as far as the cluster's CPUs / GPUs allow.
#   python train.py -m +case=A,B algo.lr=1e-4,3e-4 hydra/launcher=ray                       # a local Ray
#   python train.py -m ... hydra/launcher=ray hydra.launcher.ray.init.address=auto           # this node's cluster
#   python train.py -m ... hydra/launcher=ray hydra.launcher.ray.init.address=ray://head:10001
# With a cluster, set hydra.sweep.dir to a folder every node writes to (a shared filesystem): each job writes
# its run folder on the node that runs it. Self-contained (no defaults list) so that it composes, and
# `--cfg hydra` shows it, also where the plugin is not installed; the plugin's schema is RayLauncherConf.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:  # ray.init(**init)
    address: null            # null: start a local Ray (or join RAY_ADDRESS); auto / ray://host:10001: a cluster
    include_dashboard: false
  remote:  # ray.remote(**remote) options of each job's task
    num_cpus: ${atc.cpus:${threads},${collector.workers}}  # threads + collector workers (commands/sweeps.py)
    num_gpus: ${atc.gpus:${oc.select:device,cpu}}           # 1 where device=cuda..., else 0
    max_calls: 1             # a fresh worker process per job: torch's threads and memory start clean
    max_retries: 0           # a failed job is reported, not rerun from scratch (Ray has no time limit: train.minutes)
