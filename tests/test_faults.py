"""Faults: signals, killed workers, divergence, non-finite checkpoints, bad input, a full or read-only disk, a
crash mid-write, resume with changed settings, what is kept on disk each time, and that a resumed run continues.

Four tests run train.py as a real process (in its own session): SIGINT to train.py, SIGTERM to its process group
with two workers, SIGKILL of one of its workers, and bad input in a fresh interpreter. Everything else runs
train() in this process with the fault injected where it happens: a hook (training/hooks.py) signals this
process or kills a real worker process at the start of a phase, makes the loss or the weights non-finite, or
makes a checkpoint write fail. The runs are the tiny configs of tests/test_training.py.
"""

import errno
import hashlib
import logging
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

from atc_torchrl.checkpoint import ACTOR_PREFIX, load_checkpoint, non_finite
from atc_torchrl.errors import ConfigError, Interrupted, TrainingDiverged, WorkerFailure, WriteError
from atc_torchrl.models.policy import OBS_KEY, VALUE_KEY
from atc_torchrl.training.hooks import Hook
from atc_torchrl.training.ppo import ADV_KEY, TARGET_KEY, add_advantages
from atc_torchrl.training.trainer import Trainer, train
from tests.conftest import TINY_CHECKPOINT, compose_config
from tests.test_training import CROSS, ROOT, TINY, config

NO_EVAL = "train.eval_episodes=0"  # the final greedy evaluation is not what these tests are about
FOREVER = ["train.iterations=100000", "train.episodes=null"]  # runs until signalled
EVERY = "checkpoint.every=1"  # last.pt after every iteration: the sign that a run has made progress
WORKERS = ["collector.workers=2", "collector.parallel_episodes=2"]
CROSS_CASE = CROSS[0].split("=", 1)[1]


def tiny(*overrides):
    return config(NO_EVAL, *overrides)


def from_tiny_checkpoint(*overrides):
    """A config that resumes cleanly from the shared tiny checkpoint (its model and env settings)."""
    return compose_config([*TINY_CHECKPOINT, *overrides])


# ----- real processes ------------------------------------------------------------------------------------------
class TrainPy:
    """`python train.py TINY... overrides hydra.run.dir=run_dir`, stdout / stderr to files (no pipe to fill)."""

    def __init__(self, tmp_path: Path, run_dir: Path | None, *overrides, name: str = "train", raw: bool = False):
        """raw: `python train.py overrides` (nothing added)."""
        self.run_dir = run_dir
        self.out_path, self.err_path = tmp_path / f"{name}.stdout", tmp_path / f"{name}.stderr"
        args = ["train.py", *overrides] if raw else ["train.py", *TINY, NO_EVAL, *overrides, f"hydra.run.dir={run_dir}"]
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=out, stderr=err,
                                         start_new_session=True)  # its own process group: train.py + workers
        self.seen_children: set[int] = set()
        self._cmdline = b""  # train.py's command line, which a forked worker has too (read once exec is done)
        STARTED.append(self)

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    @property
    def stdout(self) -> str:
        return self.out_path.read_text()

    def error_lines(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.startswith("error:")]

    def wait_for(self, predicate, what: str, timeout: float = 120):
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.proc.poll() is not None:
                pytest.fail(f"train.py exited with {self.proc.returncode} before {what}:\n{self.stderr[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"no {what} within {timeout} s:\n{self.stderr[-3000:]}")
            time.sleep(0.1)

    def finish(self, timeout: float = 90) -> int:
        """The exit code; a process that does not exit in time is killed (with its workers) and fails the test."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill_all()
            pytest.fail(f"train.py hung: no exit within {timeout} s after the fault:\n{self.stderr[-3000:]}")

    def children(self) -> list[int]:
        pids = []
        for f in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            try:
                pids += [int(p) for p in f.read_text().split()]
            except OSError:  # the thread ended meanwhile
                pass
        self.seen_children.update(pids)
        return pids

    def is_worker(self, pid: int) -> bool:
        """A collector worker: forked (train.py's own command line; collector.start_method=auto on the fast
        simulator) or spawned (`spawn_main` on its command line); not the resource tracker, another child."""
        self._cmdline = self._cmdline or cmdline(self.proc.pid)
        line = cmdline(pid)
        return b"spawn_main" in line or (bool(line) and line == self._cmdline)

    def workers(self) -> list[int]:
        """The collector's worker processes."""
        return sorted(p for p in self.children() if self.is_worker(p))

    def kill_all(self):
        if self.proc.poll() is None:  # still running: its process group is certainly ours
            self.children()
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        for pid in self.seen_children:
            if alive(pid) and self.is_worker(pid):  # still our worker (not a reused pid)
                kill(pid, signal.SIGKILL)


STARTED: list[TrainPy] = []


@pytest.fixture(autouse=True)
def no_leftover_processes():
    yield
    while STARTED:
        STARTED.pop().kill_all()


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def alive(pid: int) -> bool:
    """Running (a zombie, exited but not reaped, is not)."""
    return proc_state(pid) not in ("?", "Z", "X")


def proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "?"


def kill(pid: int, sig):
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def episodes(ck: dict) -> int:
    return len(ck["tracker"]["stats"]["score"])


def episodes_logged(run_dir: Path):
    """A predicate: the run has logged finished episodes (its CSV scalars are written every iteration)."""
    return lambda: any(f.stat().st_size for f in run_dir.glob("csv/*/scalars/score_mean.csv"))


def assert_interrupted_line(line: str, name: str, last: Path) -> int:
    """The line an interrupted run ends with names the saved last.pt, its iteration and episodes -> iteration."""
    m = re.fullmatch(rf"interrupted by {name}: saved (\S+) at iteration (\d+) \((\d+) episodes\); "
                     r"continue with resume=(\S+)", line)
    assert m, line
    assert m.group(1) == m.group(4) == str(last)
    ck = load_checkpoint(last)
    assert ck["counters"]["iteration"] == int(m.group(2)) >= 1
    assert episodes(ck) == int(m.group(3))
    return int(m.group(2))


def assert_resume_continues(last: Path, run_dir: Path, *overrides):
    """resume=last runs two more iterations, and the saved episodes are the first of the resumed run's."""
    ck = load_checkpoint(last)
    n, scores = ck["counters"]["iteration"], ck["tracker"]["stats"]["score"].tolist()
    result = train(tiny(*overrides, f"train.iterations={n + 2}", f"resume={last}"), run_dir)
    assert result["iterations"] == n + 2 > n
    assert result["episodes"] >= len(scores)
    resumed = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert resumed["counters"]["iteration"] == n + 2
    assert resumed["tracker"]["stats"]["score"].tolist()[: len(scores)] == scores
    return result


# ----- in-process faults: hooks that act at the start of a phase ------------------------------------------------
class At(Hook):
    """`act(trainer)` once, at the start of the first `phase` for which `ready(trainer)` holds."""

    def __init__(self, phase: str, act, ready=lambda trainer: True):
        self.phase, self.act, self.ready, self.fired_at = phase, act, ready, None

    def on_phase_start(self, trainer, phase):
        if self.fired_at is None and phase == self.phase and self.ready(trainer):
            self.fired_at = trainer.counters["iteration"]
            self.act(trainer)


def after_episodes(n: int):
    return lambda trainer: trainer.tracker.episodes >= n


def after_iterations(n: int):
    return lambda trainer: trainer.counters["iteration"] >= n


def worker_pids(trainer) -> list[int]:
    pids = [p.pid for p in trainer.collector.procs]
    assert len(pids) == 2, pids
    return pids


def exited(child: int) -> bool:
    """A child process of this one has exited, all its threads too (it can be reaped; not reaped here)."""
    return os.waitid(os.P_PID, child, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None


def signal_and_wait(children: list[int], sig):
    """Send `sig` to these worker processes (children of this one) and wait until each has died of it: a
    zombie whose threads still exit is not yet seen as dead by the parent's wait."""
    for pid in children:
        kill(pid, sig)
    deadline = time.monotonic() + 20
    while not all(exited(p) for p in children):
        assert time.monotonic() < deadline, f"{children} outlived {signal.Signals(sig).name}"
        time.sleep(0.01)


def in_thread(fn, timeout: float = 120):
    """fn() in a daemon thread -> (its result, the exception it raised); a hang fails the test (a thread has no
    signal handlers: only for runs that no signal stops)."""
    out = {}

    def target():
        try:
            out["result"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["error"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        pytest.fail(f"hung: no end within {timeout} s after the fault")
    return out.get("result"), out.get("error")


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


# ----- 4: divergence, and checkpoints with non-finite weights -----------------------------------------------------
def nan_loss(trainer):
    """Every loss the update computes from now on is NaN."""
    real = trainer.loss.forward

    def forward(td):
        out = real(td)
        out.set("loss_objective", out.get("loss_objective") * float("nan"))
        return out

    trainer.loss.forward = forward


def infinite_steps(trainer):
    """Every optimiser step from now on takes the weights to inf / NaN (a finite loss and gradient)."""
    for group in trainer.optim.param_groups:
        group["lr"] = float("inf")


@pytest.mark.parametrize("fault,what", [(nan_loss, "loss"), (infinite_steps, "weight after the step")],
                         ids=["nan_loss", "infinite_step"])
def test_divergence_is_one_line_and_keeps_the_last_good_checkpoint(tmp_path, fault, what):
    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged) as info:
        train(tiny("train.iterations=50", EVERY), run, hooks=[At("update", fault, after_iterations(2))])
    msg = str(info.value)
    m = re.match(rf"the update diverged at iteration (\d+): 5 optimiser steps in a row had a non-finite {what} "
                 r"\(each was skipped\); lower algo.lr", msg)
    assert m and int(m.group(1)) >= 3, msg
    kept = re.findall(r"(\S+\.pt) \(iteration (\d+)\)", msg)  # what it says it kept
    assert (str(run / "checkpoints" / "last.pt"), str(int(m.group(1)) - 1)) in kept, msg
    for path, iteration in kept:
        assert load_checkpoint(path)["counters"]["iteration"] == int(iteration), msg
    for f in run.rglob("*.pt"):
        assert not non_finite(load_checkpoint(f)["loss"]), f
    assert not list(run.rglob("*.tmp"))


def test_non_finite_checkpoints_are_refused_by_evaluation_and_resume(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    from atc_torchrl.__main__ import main as command

    payload = torch.load(tiny_checkpoint, weights_only=True)
    key = next(k for k, v in payload["loss"].items() if k.startswith(ACTOR_PREFIX) and v.is_floating_point())
    payload["loss"][key].view(-1)[0] = float("nan")
    bad = tmp_path / "nan" / "checkpoints" / "last.pt"
    bad.parent.mkdir(parents=True)
    torch.save(payload, bad)
    before = bad.read_bytes()
    monkeypatch.setattr(sys, "argv", ["atc_torchrl"])  # the dispatcher sets it
    assert command(["evaluate", f"checkpoint={bad}", "episodes=2", "num_envs=2", "progress=false"]) == 2
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "not finite" in lines[0] and "Traceback" not in err, err
    named = re.search(r"\((\S+) holds NaN or inf\)", lines[0])  # the spoilt tensor (the bare network's name)
    assert named and key.endswith(named.group(1)), lines[0]
    assert not out.strip() and not (tmp_path / "nan" / "eval").exists()  # nothing played, nothing written
    with pytest.raises(ConfigError, match=rf"not finite \(\S*{re.escape(key)} holds NaN or inf\)"):
        train(from_tiny_checkpoint(f"resume={bad}", "train.iterations=2"), tmp_path / "resumed")
    assert not (tmp_path / "resumed" / "checkpoints" / "last.pt").exists()
    assert bad.read_bytes() == before


# ----- 5: resume applies this run's hyperparameters -----------------------------------------------------------
def test_resume_applies_the_new_learning_rate(tiny_checkpoint, tmp_path):
    ck = load_checkpoint(tiny_checkpoint)
    assert {g["lr"] for g in ck["optim"]["param_groups"]} != {0.00037}
    trainer = Trainer(from_tiny_checkpoint("algo.lr=0.00037", f"resume={tiny_checkpoint}"), tmp_path / "resumed")
    try:
        assert [g["lr"] for g in trainer.optim.param_groups] == [0.00037] * len(ck["optim"]["param_groups"])
        steps = {int(s["step"]) for s in trainer.optim.state_dict()["state"].values()}
        assert steps == {int(s["step"]) for s in ck["optim"]["state"].values()} and steps != {0}  # Adam restored
    finally:
        trainer.close()
    assert yaml.safe_load((tmp_path / "resumed" / "config.yaml").read_text())["algo"]["lr"] == 0.00037


# ----- 6: resume with another env config --------------------------------------------------------------------
def test_resume_with_another_case_starts_fresh_episodes_and_another_aircraft_count_is_refused(tiny_checkpoint,
                                                                                             tmp_path):
    same = train(from_tiny_checkpoint("train.iterations=2", f"resume={tiny_checkpoint}"), tmp_path / "same")
    assert "the in-process simulator state is restored" in (tmp_path / "same" / "train.log").read_text()
    b = tmp_path / "b"
    result = train(from_tiny_checkpoint("+case=B", "train.iterations=2", f"resume={tiny_checkpoint}"), b)
    assert same["iterations"] == result["iterations"] == 2 and result["case"] == "B"
    log = (b / "train.log").read_text()
    assert "resume starts fresh episodes: the env config differs from the checkpoint's in env.case" in log
    assert "the in-process simulator state is restored" not in log
    assert f"training d2mav_a on case B in {b}" in log
    with pytest.raises(ConfigError) as info:
        train(from_tiny_checkpoint(f"resume={tiny_checkpoint}", "env.aircraft=7"), tmp_path / "more_aircraft")
    msg = str(info.value)
    assert "env.aircraft=4" in msg and "asks for 7" in msg and "init_from=" in msg, msg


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


# ----- 8: disk full / read-only: WriteError naming the file, nothing partial, the previous last.pt kept --------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS], ids=["disk_full", "read_only"])
def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch, code):
    import atc_torchrl.checkpoint as checkpoint

    run = tmp_path / "run"
    last = run / "checkpoints" / "last.pt"
    attempts = []

    def failing_save(obj, f, *args, **kwargs):  # a few bytes reach the disk, then it is full
        attempts.append(Path(f))
        with open(f, "wb") as fh:
            fh.write(b"PK\x03\x04 torn")
        raise OSError(code, {errno.ENOSPC: "No space left on device", errno.EROFS: "Read-only file system"}[code])

    class FailAfterFirstCheckpoint(Hook):
        before = None

        def on_phase_end(self, trainer, phase, value):
            if phase == "checkpoint" and self.before is None:
                self.before = last.read_bytes()
                monkeypatch.setattr(checkpoint.torch, "save", failing_save)

    hook = FailAfterFirstCheckpoint()
    with pytest.raises(WriteError) as info:
        train(tiny("train.iterations=5", "checkpoint.every=1"), run, hooks=[hook])
    msg = str(info.value)
    assert str(last) in msg, msg
    assert ("No space left" if code == errno.ENOSPC else "Read-only file system") in msg, msg
    assert attempts == [last.with_name("last.pt.tmp")]  # the partial file was written, then removed
    assert not list(run.rglob("*.tmp"))
    assert last.read_bytes() == hook.before
    assert load_checkpoint(last)["counters"]["iteration"] == 1


# ----- 9: best.pt after resume --------------------------------------------------------------------------------
class BestWatch(Hook):
    """After every checkpoint phase: when best.pt was rewritten, the best score it records."""

    def __init__(self, path: Path):
        self.path, self.digest, self.scores = path, None, []

    def on_phase_end(self, trainer, phase, value):
        if phase != "checkpoint" or not self.path.is_file():
            return
        digest = hashlib.sha1(self.path.read_bytes()).hexdigest()
        if digest != self.digest:
            self.digest = digest
            score = float(load_checkpoint(self.path)["counters"]["best_score"])
            assert score == trainer.counters["best_score"]
            self.scores.append(score)


# best.pt by selection on fresh episodes (the default; here 2 episodes per mode every 4 training episodes and
# at the end), and by the training rolling score (checkpoint.select_episodes=0); short episodes (CROSS)
RULES = {"selection": (["checkpoint.select_episodes=2", "checkpoint.select_every=4"], 4),
         "training_window": ([], 5)}


@pytest.mark.parametrize("rule", sorted(RULES))
def test_resume_carries_the_best_score_and_best_pt_only_improves(tmp_path, rule):
    run = tmp_path / "run"
    best, last = run / "checkpoints" / "best.pt", run / "checkpoints" / "last.pt"
    watch = BestWatch(best)
    overrides, iterations = RULES[rule]
    common = [*CROSS, "convergence.window=3", "checkpoint.every=0", *overrides]
    train(tiny(*common, f"train.iterations={iterations}"), run, hooks=[watch])
    assert watch.scores, "no best.pt was written: the test needs finished episodes"
    ck = load_checkpoint(best)
    saved = float(ck["counters"]["best_score"])
    assert ck["counters"]["best_rule"] == rule and ("selection" in ck) == (rule == "selection")
    assert float(load_checkpoint(last)["counters"]["best_score"]) == saved == watch.scores[-1]
    first_run = len(watch.scores)

    trainer = Trainer(tiny(*common, f"train.iterations={3 * iterations}", f"resume={last}"),
                      run, hooks=[watch])  # the same run dir: the saved best.pt is the one to beat
    try:
        assert math.isfinite(trainer.counters["best_score"]) and trainer.counters["best_score"] == saved
        trainer.run()
    finally:
        trainer.close()
    assert all(a < b for a, b in zip(watch.scores, watch.scores[1:])), watch.scores  # rewritten only when higher
    assert all(s > saved for s in watch.scores[first_run:]), (saved, watch.scores)


# ----- 10: the run's log ---------------------------------------------------------------------------------------
def test_train_log_holds_the_run_lines_without_logging_set_up(tmp_path):
    log = logging.getLogger("atc_torchrl")
    level = log.level
    log.setLevel(logging.NOTSET)  # as a caller of train() that set no logging up (root: WARNING)
    root = logging.getLogger().level
    logging.getLogger().setLevel(logging.WARNING)
    try:
        train(tiny("train.iterations=1"), tmp_path / "run")
        assert log.level == logging.NOTSET  # put back
    finally:
        log.setLevel(level)
        logging.getLogger().setLevel(root)
    text = (tmp_path / "run" / "train.log").read_text()
    assert f"training d2mav_a on case A in {tmp_path / 'run'}" in text, text


# ----- 11: reproducible runs with worker processes ---------------------------------------------------------------
def test_multi_worker_runs_are_reproducible(tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("other", 1)):
        train(tiny(*WORKERS, "train.iterations=2", f"seed={seed}"), tmp_path / name)
    a, b, other = (load_checkpoint(tmp_path / n / "checkpoints" / "last.pt")["loss"] for n in ("a", "b", "other"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert any(not torch.equal(a[k], other[k]) for k in a if a[k].is_floating_point())  # the seed is applied
    # not equal because nothing happened: both updates moved the policy, by the same amount in both runs
    kl = [(tmp_path / n / "csv" / n / "scalars" / "kl_approx.csv").read_text() for n in ("a", "b")]
    assert kl[0] == kl[1] and all(abs(float(line.split(",")[1])) > 1e-7 for line in kl[0].splitlines())


# ----- 12: GAE bootstraps a truncated episode from its own last state ---------------------------------------------
class FakeBody:
    """V(obs) = 10 * obs[..., 0] + 1, written where the critic writes it."""

    def __init__(self):
        self.calls = []

    def __call__(self, td):
        self.calls.append(td.batch_size)
        td.set(VALUE_KEY, 10 * td.get(OBS_KEY)[..., :1] + 1)
        return td


def test_a_truncated_episode_bootstraps_from_its_own_last_state():
    """E=1, T=3, two aircraft slots. At t=0 the episode is truncated (time limit: done, not terminated) and a
    new one starts at t=1; slot 1's aircraft left at t=0 (terminated: nothing to bootstrap)."""
    E, T, M, K = 1, 3, 2, 2
    x = torch.tensor([1.0, 2.0, 3.0])  # slot 0's observation at t = 0, 1, 2 (slot 1: x + 0.5)
    x_next = torch.tensor([5.0, 3.0, 4.0])  # t=0: the truncated episode's final state, not t=1's first state

    def obs(v):  # [E, T, M, 2]
        per_slot = torch.stack([v, v + 0.5], dim=-1)
        return torch.stack([per_slot, torch.zeros_like(per_slot)], dim=-1).unsqueeze(0)

    def agents(v, **extra):
        return TensorDict({
            "observation": obs(v), "intruders": torch.zeros(E, T, M, K, 3),
            "intruder_mask": torch.zeros(E, T, M, K, dtype=torch.bool), "mask": torch.ones(E, T, M, dtype=torch.bool),
            **extra,
        }, batch_size=[E, T, M])

    flag = lambda rows: torch.tensor(rows, dtype=torch.bool).view(E, T, M, 1)  # noqa: E731
    stored = 10 * obs(x)[..., :1] + 1  # V(s_t) written while collecting
    reward = torch.tensor([[1.0, 0.5], [2.0, 0.25], [3.0, 0.75]]).view(E, T, M, 1)
    truncated = torch.tensor([True, False, False]).view(E, T, 1)
    batch = TensorDict({
        "agents": agents(x, state_value=stored),
        "next": TensorDict({
            "agents": agents(x_next, reward=reward, done=flag([[1, 1], [0, 0], [0, 0]]),
                             terminated=flag([[0, 1], [0, 0], [0, 0]])),
            "truncated": truncated, "done": truncated.clone(), "terminated": torch.zeros(E, T, 1, dtype=torch.bool),
        }, batch_size=[E, T]),
    }, batch_size=[E, T])
    body = FakeBody()
    add_advantages(batch, body, gamma=0.9, lmbda=0.8)
    # By hand, slot 0: V = 11, 21, 31; next V = V(5) = 51 (own last state), 31, V(4) = 41.
    #   delta = 1 + .9*51 - 11 = 35.9 (episode ends: adv0 = delta0), 2 + .9*31 - 21 = 8.9, 3 + .9*41 - 31 = 8.9
    #   adv = 35.9, 8.9 + .72 * 8.9 = 15.308, 8.9.  (Bootstrapping from the next episode's V(2) = 21: 8.9.)
    # Slot 1: V = 16, 26, 36; terminated at t=0: adv0 = 0.5 - 16 = -15.5;
    #   delta = .25 + .9*36 - 26 = 6.65, .75 + .9*46 - 36 = 6.15; adv = 6.65 + .72*6.15 = 11.078, 6.15.
    expected = torch.tensor([[35.9, -15.5], [15.308, 11.078], [8.9, 6.15]]).view(E, T, M, 1)
    torch.testing.assert_close(batch.get(ADV_KEY), expected, rtol=0, atol=1e-4)
    torch.testing.assert_close(batch.get(TARGET_KEY), expected + stored, rtol=0, atol=1e-4)


# ----- 13: the evaluation checks its output folder before playing ----------------------------------------------
def test_evaluation_fails_on_an_uncreatable_out_folder_before_playing(tmp_path, monkeypatch, capsys):
    from atc_torchrl.__main__ import main as command

    regular = tmp_path / "file.txt"
    regular.write_text("x")
    monkeypatch.setattr(sys, "argv", ["atc_torchrl"])  # the dispatcher sets it
    assert command(["evaluate", "policy=hold", f"out={regular / 'out'}", "episodes=2", "num_envs=2"]) == 2
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: cannot create the output folder {regular / 'out'}"), err
    assert "Traceback" not in err
    assert "eval:" not in err and "score" not in err, err  # no progress bar, no results table
    assert not out.strip()  # no result JSON
    assert regular.read_text() == "x"
