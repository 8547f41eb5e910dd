"""Whole-episode collection (the paper's protocol, `algo=paper`): every batch is E episodes started together
and played to their end, each ending exactly once. And the weights-only policy files (policies/): they start
runs (init_from=) but are refused by resume= with the fix."""

import pytest
import torch

from atc_torchrl.checkpoint import load_checkpoint
from atc_torchrl.errors import ConfigError
from atc_torchrl.models import make_actor_critic
from atc_torchrl.training.collect import make_collector, worker_start_method
from atc_torchrl.training.trainer import train
from tests.conftest import TINY_CHECKPOINT, compose_config
from tests.test_training import CROSS, ROOT, config

CROSS_ENV = {"case": str(ROOT / "tests" / "data" / "cross.yaml"), "aircraft": 4, "compile": False}


def test_each_batch_is_whole_episodes_each_ending_once():
    torch.manual_seed(0)
    actor, _ = make_actor_critic("d2mav_a", enc_dim=16, hidden_dim=32)
    collector, env = make_collector(CROSS_ENV, actor, 0, 3, 16, seed=0, whole_episodes=True)
    assert env is None  # nothing in flight between batches for a checkpoint to carry
    batches = iter(collector)
    for _ in range(2):
        b = next(batches)
        assert b.shape[0] == 3
        assert (b.get(("stats", "steps"))[:, 0] == 0).all()  # every episode starts in this batch
        done = b.get(("next", "done")).squeeze(-1)
        assert (done.sum(1) == 1).all()  # ... and ends in it, once
        assert done[:, -1].any()  # the batch ends with the last episode to end
        end = done.float().argmax(1)
        steps = torch.arange(b.shape[1])
        waiting = steps.unsqueeze(0) > end.unsqueeze(1)  # after its end an episode waits with no aircraft
        assert not b.get(("agents", "mask")).any(-1)[waiting].any()
        assert (b.get(("next", "stats", "score"))[torch.arange(3), end] == b.get(("next", "stats", "score"))[:, -1]).all()
        assert not b.get(("next", "truncated")).any()


def test_train_with_the_paper_settings_plays_whole_episodes(tmp_path):
    cfg = config(*CROSS, "algo=paper", "collector.parallel_episodes=3", "train.iterations=2")
    assert cfg["algo"]["lr"] == 1e-4 and cfg["algo"]["critic_coef"] == 1.0 and cfg["collector"]["whole_episodes"]
    result = train(cfg, tmp_path)
    assert result["iterations"] == 2 and result["episodes"] == 6  # exactly 3 whole episodes per update


def test_whole_episodes_with_worker_processes_is_one_error():
    with pytest.raises(ConfigError, match="collector.workers=0"):
        from atc_torchrl.config import to_train_config
        to_train_config(config("collector.whole_episodes=true", "collector.workers=2"))


def test_resume_from_a_weights_only_policy_file_names_init_from(tiny_checkpoint, tmp_path):
    from atc_torchrl.checkpoint import save_checkpoint

    ck = load_checkpoint(tiny_checkpoint)
    small = tmp_path / "policy.pt"
    save_checkpoint(small, {k: ck[k] for k in ("config", "loss")})
    with pytest.raises(ConfigError, match="init_from="):
        train(compose_config([*TINY_CHECKPOINT, f"resume={small}"]), tmp_path / "resumed")
    result = train(compose_config([*TINY_CHECKPOINT, f"init_from={small}"]), tmp_path / "init")
    assert result["iterations"] == 1


def test_workers_fork_on_the_fast_simulator_and_spawn_for_bluesky():
    """collector.start_method=auto: forked workers start at once; BlueSky keeps its simulator per spawned
    process (a GPU run spawns too: CUDA cannot be used in a forked child); a set method is kept."""
    assert worker_start_method("auto", "vector") == ("spawn" if torch.cuda.is_initialized() else "fork")
    assert worker_start_method("auto", "bluesky") == "spawn"
    assert worker_start_method("spawn", "vector") == "spawn" and worker_start_method("fork", "bluesky") == "fork"
