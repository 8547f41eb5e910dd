# workers = 0 collects in this process; W > 0 runs W synchronous worker processes (MultiSyncCollector)
workers: 0
parallel_episodes: 30   # the paper's 30 parallel workers: episodes collected side by side per update
envs_per_worker: null   # null = parallel_episodes / max(workers, 1)
steps: 128              # decision steps per episode stream per update (ours)
