"""Bad input to train.py: one `error:` line, exit 2, no run directory, before any work; checked through train.py's
own entry point in this process, and once in a fresh interpreter (a real process)."""

import sys

import pytest

from tests.faults_helpers import NO_EVAL, TrainPy, no_leftover_processes  # noqa: F401 - autouse: kills what a test left
from tests.test_training import ROOT, TINY


# ----- 7: bad input: one line, exit 2, before any work ---------------------------------------------------------
BAD = [
    ("algo.lr=-1", "error: algo.lr = -1.0: must be a positive number"),
    ("algo.minibatch_size=0", "error: algo.minibatch_size = 0: must be a positive integer"),
    ("algo.minibatch_size=1", "error: algo.minibatch_size = 1: must be at least 2 agent-steps"),
    ("collector.steps=0", "error: collector.steps = 0: must be a positive integer"),
    ("algo.epochs=0", "error: algo.epochs = 0: must be a positive integer"),
    ("checkpoint.select_episodes=-1", "error: checkpoint.select_episodes = -1: must be a non-negative integer"),
    ("checkpoint.select_every=0", "error: checkpoint.select_every = 0: must be a positive integer"),
    ("collector.parallel_episodes=0", "error: collector.parallel_episodes = 0: must be a positive integer"),
    ("collector.start_method=thread",
     "error: collector.start_method='thread': choose one of auto, fork, spawn, forkserver"),
    ("env.aircraft=abc", "error: Error merging override env.aircraft=abc"),
    ("env.nope=1", "error: Could not override 'env.nope'"),
    ("hydra.run.dir=<file>/run", "error: the run directory (hydra.run.dir) <file>/run cannot be created"),
]


def bad_args(tmp_path, bad):
    """train.py's arguments for a bad value; a run that wrongly starts stops after one iteration."""
    regular = tmp_path / "file.txt"
    regular.write_text("not a folder\n")
    run_dir = regular / "run" if bad.startswith("hydra.run.dir") else tmp_path / "run"
    value = [] if "<file>" in bad else [bad]
    return [*TINY, NO_EVAL, "train.iterations=1", f"hydra.run.dir={run_dir}", *value], run_dir


@pytest.mark.parametrize("bad,want", BAD, ids=[b for b, _ in BAD])
def test_bad_value_is_one_error_line_and_no_run_dir(tmp_path, monkeypatch, capsys, bad, want):
    """train.py's own entry point (its `__main__` block) in this process: the preflight is the same code as in
    a fresh process, without seconds of imports each; test_a_bad_value_in_a_real_process runs one for real."""
    import runpy

    args, run_dir = bad_args(tmp_path, bad)
    monkeypatch.setattr(sys, "argv", ["train.py", *args])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(str(ROOT / "train.py"), run_name="__main__")
    out, err = capsys.readouterr()
    assert info.value.code == 2, err
    assert len(err.splitlines()) == 1, err  # one line: no traceback, no Hydra report
    assert err.startswith(want.replace("<file>", str(tmp_path / "file.txt"))), err
    assert not out and not run_dir.exists()
    assert (tmp_path / "file.txt").read_text() == "not a folder\n"


def test_a_bad_value_in_a_real_process(tmp_path):
    """A fresh interpreter prints nothing else either (no warning of an import, no Hydra report)."""
    bad, want = BAD[-2]  # an unknown key: Hydra's error
    args, run_dir = bad_args(tmp_path, bad)
    p = TrainPy(tmp_path, None, *args, name="bad", raw=True)
    assert p.finish() == 2, p.stderr[-3000:]
    assert p.stderr.splitlines() == p.error_lines() and len(p.error_lines()) == 1, p.stderr[-3000:]
    assert p.error_lines()[0].startswith(want), p.stderr
    assert not p.stdout.strip() and not run_dir.exists()
