"""Training end to end: train.py runs (in-process and with worker processes), resume equals an uninterrupted
run, bad checkpoints get one clear error, the sweep runs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from atc_torchrl.errors import ConfigError
from atc_torchrl.checkpoint import load_checkpoint
from atc_torchrl.training.trainer import train

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "model.enc_dim=16", "model.hidden_dim=32", "collector.parallel_episodes=4", "collector.steps=16",
    "env.aircraft=6", "env.arrival_min_s=36", "env.arrival_max_s=60", "logger.wandb.enabled=false",
    "algo.minibatch_size=256", "algo.epochs=2", "threads=1",
]


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(compose("config", overrides=[*TINY, *overrides]), resolve=True)


def run_train_py(tmp_path, *overrides, timeout=300):
    cmd = [sys.executable, "train.py", *TINY, *overrides, f"hydra.run.dir={tmp_path}"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), p


def test_train_py_in_process_writes_run_dir_and_result(tmp_path):
    result, _ = run_train_py(tmp_path, "train.iterations=3", "logger.wandb.enabled=true")
    assert result["iterations"] == 3 and result["case"] == "A"
    for name in ("config.yaml", "result.json", "checkpoints/last.pt"):
        assert (tmp_path / name).is_file(), name
    assert json.loads((tmp_path / "result.json").read_text()) == result
    assert list((tmp_path / "csv").rglob("score_rolling.csv")) or list((tmp_path / "csv").rglob("loss_objective.csv"))
    assert list((tmp_path / "wandb").glob("offline-run-*")), "W&B offline run missing"


def test_train_py_with_worker_processes(tmp_path):
    result, _ = run_train_py(tmp_path, "collector.workers=2", "train.iterations=2", timeout=400)
    assert result["iterations"] == 2
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert "env" not in ck  # worker simulators are not checkpointed: resume starts fresh episodes there


def test_resume_equals_uninterrupted_run(tmp_path):
    full = tmp_path / "full"
    train(config("train.iterations=4", "checkpoint.every=100"), full)
    first = tmp_path / "first"
    train(config("train.iterations=2"), first)
    resumed = tmp_path / "resumed"
    train(config("train.iterations=4", f"resume={first / 'checkpoints' / 'last.pt'}"), resumed)
    a = load_checkpoint(full / "checkpoints" / "last.pt")
    b = load_checkpoint(resumed / "checkpoints" / "last.pt")
    assert a["counters"]["iteration"] == b["counters"]["iteration"] == 4
    for k in a["loss"]:
        torch.testing.assert_close(a["loss"][k], b["loss"][k], rtol=0, atol=0, msg=k)
    assert a["tracker"]["stats"]["score"].tolist() == b["tracker"]["stats"]["score"].tolist()
    torch.testing.assert_close(a["env"]["state"]["s"], b["env"]["state"]["s"], rtol=0, atol=0)


def test_corrupt_and_mismatched_checkpoints_get_one_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(ConfigError, match="corrupt"):
        train(config(f"resume={bad}", "train.iterations=1"), tmp_path / "r1")
    assert bad.read_bytes() == b"\x00not a checkpoint" * 10  # never overwritten
    with pytest.raises(ConfigError, match="no such file"):
        train(config(f"resume={tmp_path / 'missing.pt'}", "train.iterations=1"), tmp_path / "r2")
    train(config("train.iterations=1"), tmp_path / "ok")
    with pytest.raises(ConfigError, match="does not match"):
        train(config("model.hidden_dim=48", f"resume={tmp_path / 'ok' / 'checkpoints' / 'last.pt'}"), tmp_path / "r3")


def test_sweep_runs_every_combination(tmp_path):
    cmd = [sys.executable, "train.py", "-m", *TINY, "+case=A,B", "algo.lr=1e-4,3e-4", "train.iterations=1",
           f"hydra.sweep.dir={tmp_path}"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    results = sorted(tmp_path.rglob("result.json"))
    assert len(results) == 4
    cases = sorted(json.loads(r.read_text())["case"] for r in results)
    assert cases == ["A", "A", "B", "B"]


def test_train_py_bad_override_is_one_clear_error(tmp_path):
    cmd = [sys.executable, "train.py", *TINY, "env.aircraft=0", f"hydra.run.dir={tmp_path}"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "error: env.aircraft = 0: must be a positive integer" in p.stderr
    assert "Traceback" not in p.stderr
