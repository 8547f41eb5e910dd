"""collector.backend=ray: training end to end on a local Ray, the remote collectors playing the learner's
weights after each update, a lost remote collector named in one line, and one-line errors for a bad address
or a missing Ray."""

import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from atc_torchrl.config import CollectorConfig
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, WorkerFailure
from atc_torchrl.training import ray_collect
from atc_torchrl.training.collect import make_collector, sync_weights

ray = pytest.importorskip("ray", reason='Ray is an optional extra: pip install -e ".[ray]"')

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env.aircraft=4", "collector.parallel_episodes=2", "collector.steps=16", "train.episodes=2",
        "env.compile=false", "checkpoint.select_episodes=0", "train.eval_episodes=0", "logger.wandb.enabled=false",
        "threads=1", "collector.backend=ray"]
NET_KEYS = [("agents", k) for k in ("observation", "intruders", "intruder_mask", "mask")]


def train_py(tmp_path, *overrides):
    return subprocess.run([sys.executable, "train.py", *TINY, *overrides, f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=180)


def test_train_py_on_a_local_ray_trains_case_a(tmp_path):
    p = train_py(tmp_path, "collector.workers=2", "collector.ray_num_cpus=2")
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["case"] == "A" and result["episodes"] >= 2 and result["iterations"] >= 1
    assert json.loads(p.stdout.strip().splitlines()[-1]) == result


def test_remote_collectors_play_the_learners_weights_and_a_lost_one_is_named():
    from atc_torchrl.models import make_actor_critic

    torch.manual_seed(0)
    actor, _ = make_actor_critic("d2mav_a")
    body = actor.module[0]
    env_cfg = asdict(EnvConfig(aircraft=4, compile=False))
    collector, env = make_collector(env_cfg, actor, workers=1, envs_per_worker=2, steps=8, seed=0, backend="ray",
                                    ray_num_cpus=1)
    try:
        assert env is None
        it = iter(collector)
        for update in range(2):  # before any update, then after one: the batch's logits are the learner's
            batch = next(it)
            assert batch.shape == (1, 2, 8)  # [W, E, T], as MultiSyncCollector stacks it
            flat = batch.reshape(-1, 8)
            with torch.no_grad():
                logits = body(flat.select(*NET_KEYS).clone()).get(("agents", "logits"))
            mask = flat.get(("agents", "mask"))
            assert mask.any()
            torch.testing.assert_close(flat.get(("agents", "logits"))[mask], logits[mask])
            with torch.no_grad():
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            sync_weights(collector)
        remote = ray.get(collector.remote_collectors[0].get_distant_attr.remote("policy"))
        for (name, mine), theirs in zip(actor.named_parameters(), remote.parameters()):
            torch.testing.assert_close(theirs, mine, msg=name)
        ray.kill(collector.remote_collectors[0])
        with pytest.raises(WorkerFailure) as lost:
            next(it)
        msg = str(lost.value)
        assert "\n" not in msg and msg.startswith("collection failed: ray collector 0 (actor ") and "lost" in msg, msg
    finally:
        collector.shutdown(raise_on_error=False)
    assert not ray.is_initialized()  # the Ray this run started is stopped with the collector


def test_an_unreachable_address_is_one_error_line(tmp_path):
    p = train_py(tmp_path, "collector.workers=1", "collector.ray_address=127.0.0.1:9")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr[-2000:]
    assert lines[0].startswith("error: collector.ray_address=127.0.0.1:9: no Ray cluster answers there")
    assert "ray start --head" in lines[0]


def test_bad_settings_and_a_missing_ray_are_one_clear_error(monkeypatch):
    for bad, needle in (({"ray_address": "http://x"}, "host:port or ray://host:port"),
                        ({"backend": "dask"}, "choose local or ray"),
                        ({"backend": "ray", "workers": 0}, "collector.workers>=1")):
        with pytest.raises(ConfigError, match=needle):
            CollectorConfig(**bad)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[ray\]"'):
        ray_collect.import_ray()
