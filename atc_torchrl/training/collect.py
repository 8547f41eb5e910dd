"""Collection with TorchRL: in-process (workers = 0) or W synchronous worker processes, each running one
batched environment of E episodes."""

from __future__ import annotations

import functools
import os

import torch
from torchrl.collectors import Collector, MultiSyncCollector

from atc_torchrl.envs import make_env
from atc_torchrl.utils.seeding import derive_seed


def env_factory(env_cfg: dict, num_envs: int, seed: int, device="cpu"):
    """A picklable constructor (worker processes are spawned)."""
    return functools.partial(make_env, num_envs=num_envs, seed=seed, device=device, **env_cfg)


def make_collector(env_cfg: dict, policy, workers: int, envs_per_worker: int, steps: int, seed: int, env=None):
    """frames per batch = workers x envs x steps; the batch comes back as [workers * envs, steps]."""
    if workers == 0:
        env = env or env_factory(env_cfg, envs_per_worker, derive_seed(seed, "train/0"))()
        return Collector(
            env, policy, frames_per_batch=envs_per_worker * steps, total_frames=-1, auto_register_policy_transforms=False
        ), env
    makers = [env_factory(env_cfg, envs_per_worker, derive_seed(seed, f"train/{w}")) for w in range(workers)]
    # Spawned workers wait for their first weights for WEIGHT_SYNC_TIMEOUT s (torchrl 0.14: 60 s; a second
    # constant, TORCHRL_WEIGHT_SYNC_TIMEOUT, 120 s); 30 workers importing torch on 2 cores take longer than
    # that to start. Workers read both when they import torchrl, after this process has set them.
    for var in ("WEIGHT_SYNC_TIMEOUT", "TORCHRL_WEIGHT_SYNC_TIMEOUT"):
        os.environ.setdefault(var, str(max(120, 30 * workers)))
    threads = torch.get_num_threads()
    collector = MultiSyncCollector(
        makers, policy, frames_per_batch=workers * envs_per_worker * steps, total_frames=-1, cat_results="stack",
        auto_register_policy_transforms=False,
    )
    torch.set_num_threads(threads)  # MultiSyncCollector lowers the learner's thread count; set it back
    return collector, None
