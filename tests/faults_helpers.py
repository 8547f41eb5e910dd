"""Shared pieces of the fault tests (tests/test_faults*.py): the tiny configs, train.py as a real process
(TrainPy, with an autouse fixture that kills what a test left running: import it into a test module that starts
one), /proc helpers, hooks that inject a fault at the start of a phase, and checks of an interrupted run."""

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from atc_torchrl.checkpoint import load_checkpoint
from atc_torchrl.training.hooks import Hook
from atc_torchrl.training.trainer import train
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
