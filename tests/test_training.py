"""Training end to end: train.py runs (in-process and with worker processes), resume equals an uninterrupted
run, bad checkpoints get one clear error, the sweep runs."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from atc_torchrl.errors import ConfigError
from atc_torchrl.checkpoint import load_checkpoint
from atc_torchrl.training.trainer import train

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "model.enc_dim=16", "model.hidden_dim=32", "collector.parallel_episodes=4", "collector.steps=16",
    "env.aircraft=6", "env.arrival_min_s=36", "env.arrival_max_s=60", "logger.wandb.enabled=false",
    "algo.minibatch_size=256", "algo.epochs=2", "threads=1",
    # What these runs test is training: no final 50-episode evaluation and no torch.compile of the simulator
    # (auto compiles at >= 16 episodes side by side, e.g. that evaluation); a test that wants either sets it.
    "train.eval_episodes=0", "env.compile=false",
]
# Short episodes: two 60 nm routes crossing (tests/data/cross.yaml), 4 aircraft, so that episodes end and
# restart within a few 32-step iterations (a case-A episode lasts at least 134 steps).
CROSS = [f"env.case={ROOT / 'tests' / 'data' / 'cross.yaml'}", "env.aircraft=4", "collector.steps=32"]


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(compose("config", overrides=[*TINY, *overrides]), resolve=True)


def run_train_py(tmp_path, *overrides, timeout=300):
    cmd = [sys.executable, "train.py", *TINY, *overrides, f"hydra.run.dir={tmp_path}"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), p


def _csv(run_dir, name):
    paths = list((run_dir / "csv").rglob(f"{name}.csv"))
    assert len(paths) == 1, f"{name}.csv: {paths or 'not written'}"
    path = paths[0]
    return [(int(step), float(v)) for step, v in (line.split(",") for line in path.read_text().splitlines())]


def test_train_py_in_process_writes_run_dir_and_result(tmp_path):
    result, _ = run_train_py(tmp_path, *CROSS, "train.iterations=3", "train.eval_episodes=4",
                             "logger.wandb.enabled=true")
    assert result["iterations"] == 3 and result["case"] == CROSS[0].split("=", 1)[1]
    for name in ("config.yaml", "result.json", "checkpoints/last.pt"):
        assert (tmp_path / name).is_file(), name
    assert json.loads((tmp_path / "result.json").read_text()) == result
    assert result["episodes"] > 0 and result["eval"]["episodes"] == 4  # the final greedy evaluation ran
    # one CSV row per iteration for each scalar; the last rolling score is the result's
    rolling, objective = _csv(tmp_path, "score_rolling"), _csv(tmp_path, "loss_objective")
    assert [step for step, _ in rolling] == [step for step, _ in objective] == [1, 2, 3]
    assert rolling[-1][1] == pytest.approx(result["score_rolling"], abs=1e-4)
    assert all(math.isfinite(v) for _, v in rolling + objective)
    assert list((tmp_path / "wandb").glob("offline-run-*")), "W&B offline run missing"


def test_train_with_worker_processes(tmp_path):
    """train() with two spawned collector workers, in this process (tests/test_faults.py runs train.py with
    workers for real: reproducibility, signals, a killed worker)."""
    result = train(config("collector.workers=2", "train.iterations=2"), tmp_path)
    assert result["iterations"] == 2
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert ck["counters"]["iteration"] == 2 and ck["counters"]["frames"] == 2 * 4 * 16  # 2 workers x 2 episodes
    assert "env" not in ck  # worker simulators are not checkpointed: resume starts fresh episodes there


def assert_identical(a, b, where="checkpoint"):
    """Nested dicts / lists of tensors and plain values, equal bit for bit (dtype and shape too)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (where, sorted(a), sorted(b) if isinstance(b, dict) else b)
        for k in a:
            assert_identical(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    else:
        assert a == b, (where, a, b)


def test_resume_equals_uninterrupted_run(tmp_path):
    """4 iterations in one go == 2 iterations, then resumed for 2 more: episodes end and restart in both
    halves (the second half's new episodes come from the restored scenario generator), and the whole
    checkpoint (weights, optimiser, counters, episode stats, RNG streams, every tensor of the episodes in
    flight, their last observation and generator) is the same bit for bit."""
    full = tmp_path / "full"
    train(config(*CROSS, "train.iterations=4", "checkpoint.every=100"), full)
    first = tmp_path / "first"
    train(config(*CROSS, "train.iterations=2"), first)
    resumed = tmp_path / "resumed"
    train(config(*CROSS, "train.iterations=4", f"resume={first / 'checkpoints' / 'last.pt'}"), resumed)
    h = load_checkpoint(first / "checkpoints" / "last.pt")
    a = load_checkpoint(full / "checkpoints" / "last.pt")
    b = load_checkpoint(resumed / "checkpoints" / "last.pt")
    envs = 4  # collector.parallel_episodes of TINY
    # the test means something: episodes ended, and new ones started, in each half
    assert 0 < len(h["tracker"]["stats"]["score"]) < len(a["tracker"]["stats"]["score"])
    assert envs < h["env"]["episodes_started"] < a["env"]["episodes_started"]
    assert a["counters"]["iteration"] == b["counters"]["iteration"] == 4
    for ck in (a, b):
        del ck["config"], ck["counters"]["wall_s"]  # the run's own settings (resume=, checkpoint.every) and clock
    assert sorted(a) == sorted(b) and {"env", "tracker", "counters", "loss", "optim", "rng"} <= set(a)
    assert set(a["env"]) >= {"state", "obs", "rng", "episodes_started"}
    for k in ["env", "tracker", *sorted(set(a) - {"env", "tracker"})]:
        assert_identical(a[k], b[k], k)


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


def run_train_py_here(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """train.py's `__main__` block in this process (argv patched): the same code as `python train.py args`
    without 3 s of imports; -> (exit code, stdout, stderr)."""
    import logging
    import runpy

    # Hydra's job logging and train.py's setup_logging configure the process's loggers (root handlers bound to
    # this test's captured streams): put every logger back as it was, so that later tests see no trace of it.
    loggers = [logging.getLogger(), *(v for v in logging.Logger.manager.loggerDict.values() if isinstance(v, logging.Logger))]
    saved = [(lg, list(lg.handlers), lg.level, lg.propagate, lg.disabled) for lg in loggers]
    monkeypatch.setattr(sys, "argv", ["train.py", *args])
    monkeypatch.setenv("TORCHRL_CONSOLE_STREAM", os.environ.get("TORCHRL_CONSOLE_STREAM", "stderr"))
    code = 0
    try:
        runpy.run_path(str(ROOT / "train.py"), run_name="__main__")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        for lg, handlers, level, propagate, disabled in saved:
            lg.handlers[:] = handlers
            lg.setLevel(level)
            lg.propagate, lg.disabled = propagate, disabled
        for name, lg in list(logging.Logger.manager.loggerDict.items()):  # loggers the run created
            if isinstance(lg, logging.Logger) and all(lg is not s[0] for s in saved):
                lg.handlers.clear()
        torch.set_num_threads(1)  # the runs set threads= for this process
    out, err = capsys.readouterr()
    return code, out, err


def test_sweep_runs_every_combination(tmp_path, monkeypatch, capsys):
    code, _, err = run_train_py_here(monkeypatch, capsys, "-m", *TINY, "+case=A,B", "algo.lr=1e-4,3e-4",
                                     "train.iterations=1", f"hydra.sweep.dir={tmp_path}")
    assert code == 0, err[-3000:]
    results = sorted(tmp_path.rglob("result.json"))
    assert len(results) == 4
    runs = sorted((json.loads(r.read_text())["case"], yaml.safe_load((r.parent / "config.yaml").read_text())["algo"]["lr"])
                  for r in results)
    assert runs == [("A", 1e-4), ("A", 3e-4), ("B", 1e-4), ("B", 3e-4)]


def test_train_py_bad_override_is_one_clear_error(tmp_path, monkeypatch, capsys):
    code, out, err = run_train_py_here(monkeypatch, capsys, *TINY, "env.aircraft=0", f"hydra.run.dir={tmp_path / 'run'}")
    assert code == 2
    assert err.strip() == "error: env.aircraft = 0: must be a positive integer"  # one line, no traceback
    assert not out and not (tmp_path / "run").exists()
