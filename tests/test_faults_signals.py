"""Faults by signal: SIGINT / SIGTERM save a final last.pt and the run resumes, a crash mid-write keeps a loadable
last.pt, a killed worker is one error line, SIGTERM to the whole process group still saves last.pt.

Three tests run train.py as a real process (in its own session): SIGINT to train.py, SIGTERM to its process
group with two workers, SIGKILL of one of its workers. Their in-process twins run train() here with the signal
sent by a hook (tests/faults_helpers.py) at the start of a phase, to this process or to real worker processes.
"""

import os
import re
import signal
import time
from pathlib import Path

import pytest

from atc_torchrl.checkpoint import load_checkpoint, non_finite
from atc_torchrl.errors import Interrupted, WorkerFailure
from atc_torchrl.training.trainer import train
from tests.faults_helpers import (  # noqa: F401 - no_leftover_processes: autouse, kills what a test left running
    CROSS_CASE, EVERY, FOREVER, WORKERS, At, TrainPy, after_episodes, after_iterations, alive, assert_interrupted_line,
    assert_resume_continues, cmdline, episodes, episodes_logged, in_thread, kill, no_leftover_processes, proc_state,
    signal_and_wait, tiny, worker_pids,
)
from tests.test_training import CROSS


# ----- 1: SIGINT / SIGTERM: a final last.pt, exit 130 / 143, resume continues ------------------------------------
def test_sigint_to_train_py_saves_last_pt_and_resume_continues(tmp_path):
    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    p = TrainPy(tmp_path, run, *CROSS, *FOREVER, "checkpoint.every=0")  # only the final save writes last.pt
    p.wait_for(episodes_logged(run), "a finished episode")
    assert not last.exists()
    p.proc.send_signal(signal.SIGINT)
    assert p.finish() == 128 + signal.SIGINT
    err = p.stderr
    assert "Traceback" not in err, err[-3000:]
    assert_interrupted_line(err.strip().splitlines()[-1], "SIGINT", last)
    assert episodes(load_checkpoint(last)) >= 1
    assert not list(run.rglob("*.tmp"))
    log = (run / "train.log").read_text()
    assert f"training d2mav_a on case {CROSS_CASE} in {run}" in log
    assert "SIGINT received: stopping after this phase" in log
    assert_resume_continues(last, tmp_path / "resumed", *CROSS)


def test_sigterm_in_process_saves_last_pt_and_resume_continues(tmp_path):
    """The same in this process: SIGTERM at the start of a collection, once episodes have finished."""
    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    hook = At("collect", lambda t: os.kill(os.getpid(), signal.SIGTERM), after_episodes(1))
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as info:
        train(tiny(*CROSS, *FOREVER, "checkpoint.every=0"), run, hooks=[hook])
    assert info.value.signum == signal.SIGTERM
    assert assert_interrupted_line(str(info.value), "SIGTERM", last) == hook.fired_at  # the phase it came in ended
    assert episodes(load_checkpoint(last)) >= 1 and not list(run.rglob("*.tmp"))
    assert "SIGTERM received: stopping after this phase" in (run / "train.log").read_text()
    assert signal.getsignal(signal.SIGTERM) is handler  # the run's handler is gone
    assert_resume_continues(last, tmp_path / "resumed", *CROSS)


# ----- 2: a crash mid-write (SIGKILL of the learner): last.pt still loads, a stale .tmp breaks nothing ------------
class Crash(BaseException):
    """What the write sees of a process killed in the middle of it: nothing after that point runs."""


def test_a_crash_mid_write_keeps_a_loadable_last_pt(tmp_path, monkeypatch):
    import atc_torchrl.checkpoint as checkpoint

    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    real_save = checkpoint.torch.save

    def torn_save(obj, f, *args, **kwargs):  # half the file reaches the disk, then the process dies
        real_save(obj, f, *args, **kwargs)
        Path(f).write_bytes(Path(f).read_bytes()[: Path(f).stat().st_size // 2])
        raise Crash

    before = {}

    def crash_in_the_next_write(trainer):
        before["bytes"] = last.read_bytes()
        monkeypatch.setattr(checkpoint.torch, "save", torn_save)

    with pytest.raises(Crash):  # in the checkpoint phase of iteration 4, which would rewrite last.pt
        train(tiny(*CROSS, *FOREVER, EVERY), run, hooks=[At("checkpoint", crash_in_the_next_write, after_iterations(4))])
    monkeypatch.setattr(checkpoint.torch, "save", real_save)
    assert last.read_bytes() == before["bytes"]  # the previous complete checkpoint, never a torn one
    ck = load_checkpoint(last)
    assert ck["counters"]["iteration"] == 3 and not non_finite(ck["loss"]) and episodes(ck) >= 1
    tmp = last.with_name("last.pt.tmp")
    if not tmp.exists():  # what a SIGKILL in the middle of a write leaves (a Python exception cleans it up)
        tmp.write_bytes(before["bytes"][: len(before["bytes"]) // 2])
    assert_resume_continues(last, run, *CROSS)  # resumed in the same run dir: the stale .tmp is overwritten, renamed
    assert not list(run.rglob("*.tmp"))


# ----- 3: a killed worker: one error line, exit 1, no hang -------------------------------------------------------
def test_sigkill_of_a_worker_of_train_py_is_one_error_line(tmp_path):
    """A worker killed while the learner is in a long update (workers idle, waiting for its weights): torchrl's
    weight sync waited for the dead worker's acknowledgement for ever (a hang)."""
    run = tmp_path / "run"
    p = TrainPy(tmp_path, run, *WORKERS, *FOREVER, "checkpoint.every=0", "algo.epochs=300")  # an update: ~3 s
    p.wait_for(lambda: any(f.stat().st_size for f in run.glob("csv/*/scalars/loss_objective.csv")),
               "the first iteration", timeout=180)
    workers = p.workers()
    assert len(workers) == 2, (workers, [cmdline(c) for c in p.children()])
    time.sleep(1.0)  # past the next (short) collection, into the long update
    deadline = time.monotonic() + 20
    while proc_state(workers[0]) != "S" and time.monotonic() < deadline:  # sleeping on their pipe
        time.sleep(0.01)
    victim = workers[0]
    kill(victim, signal.SIGKILL)
    rc = p.finish(timeout=90)
    err = p.stderr
    assert rc == 1, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    lines = p.error_lines()
    assert len(lines) == 1, err[-3000:]
    assert re.match(rf"error: collection failed: worker \d \(pid {victim}\) killed by SIGKILL", lines[0]), lines
    time.sleep(0.5)
    assert not [w for w in workers if alive(w)], "worker processes outlived train.py"


@pytest.mark.parametrize("phase", ["update", "collect"])
def test_sigkill_of_a_worker_in_process_is_a_worker_failure(tmp_path, phase):
    """update: the workers wait for the new weights (the sync must not wait for a dead one); collect: the learner
    waits for their batch. Real worker processes, killed at the start of the phase of the second iteration."""
    killed = {}

    def kill_one(trainer):
        killed["workers"] = worker_pids(trainer)
        signal_and_wait(killed["workers"][:1], signal.SIGKILL)

    hook = At(phase, kill_one, after_iterations(1))
    _, error = in_thread(lambda: train(tiny(*WORKERS, *FOREVER, "checkpoint.every=0", "algo.epochs=1"),
                                       tmp_path / "run", hooks=[hook]))
    assert isinstance(error, WorkerFailure), repr(error)
    victim = killed["workers"][0]
    assert re.match(rf"collection failed: worker 0 \(pid {victim}\) killed by SIGKILL", str(error)), str(error)
    time.sleep(0.5)
    assert not [w for w in killed["workers"] if alive(w)], "worker processes outlived the run"


def test_sigterm_to_the_process_group_of_train_py_with_workers_saves_last_pt(tmp_path):
    """A scheduler (SLURM's scancel, systemd, `kill -TERM -PGID`) signals every process of the run: the workers
    die of it too (here while they step their episodes), and the run still ends as interrupted with last.pt
    saved, not as a worker failure."""
    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    p = TrainPy(tmp_path, run, *WORKERS, *FOREVER, "checkpoint.every=0", "collector.steps=200", "algo.epochs=1")
    p.wait_for(lambda: any(f.stat().st_size for f in run.glob("csv/*/scalars/loss_objective.csv")),
               "the first iteration", timeout=180)
    workers = p.workers()
    assert len(workers) == 2, (workers, [cmdline(c) for c in p.children()])
    deadline = time.monotonic() + 20
    while proc_state(workers[0]) != "R" and time.monotonic() < deadline:  # stepping: the learner waits
        time.sleep(0.01)
    assert not last.exists()  # checkpoint.every=0: only the final save writes it
    os.killpg(p.proc.pid, signal.SIGTERM)  # its own session (start_new_session): the run's processes only
    assert p.finish() == 128 + signal.SIGTERM, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and not p.error_lines(), p.stderr[-3000:]
    assert_interrupted_line(p.stderr.strip().splitlines()[-1], "SIGTERM", last)


@pytest.mark.parametrize("phase", ["update", "collect"])
def test_sigterm_to_the_workers_and_the_learner_in_process_saves_last_pt(tmp_path, phase):
    """The same in this process: SIGTERM to both workers and the learner at the start of a phase. collect: the
    collection fails on the dead workers, and the run ends as interrupted; update: no weights are sent to them."""
    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"

    def terminate_all(trainer):
        signal_and_wait(worker_pids(trainer), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)

    hook = At(phase, terminate_all, after_iterations(1))
    with pytest.raises(Interrupted) as info:
        train(tiny(*WORKERS, *FOREVER, "checkpoint.every=0", "algo.epochs=1"), run, hooks=[hook])
    assert info.value.signum == signal.SIGTERM
    iteration = assert_interrupted_line(str(info.value), "SIGTERM", last)
    assert iteration == hook.fired_at + (phase == "update")  # an interrupted collection trains nothing
