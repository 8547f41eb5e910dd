# Collection: CollectorConfig in atc_torchrl/config.py. workers=0 collects in this process; W > 0 runs W
# synchronous worker processes (MultiSyncCollector) of parallel_episodes / W episodes each.
defaults:
  - base_collector
  - _self_
