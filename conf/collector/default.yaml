# Collection: CollectorConfig in atc_torchrl/config.py. workers=0 collects in this process; W > 0 runs W
# synchronous worker processes (MultiSyncCollector) of parallel_episodes / W episodes each, or, with
# backend=ray, W Ray remote collectors (pip install -e ".[ray]"): on a local Ray the run starts
# (ray_address=null, ray_num_cpus CPUs) or on a running cluster (ray_address=auto | host:port | ray://host:port).
defaults:
  - base_collector
  - _self_
