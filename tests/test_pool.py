"""The experiments' process pool on SIGTERM: every running job gets one signal and saves (however long its
phase takes to end), no queued job starts, and the errors the jobs raise survive the trip back."""

import os
import pickle
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from atc_torchrl import errors

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Task:
    name: str
    save_s: float  # how long its phase runs on after the signal, before the checkpoint is written


def stoppable_job(name: str, folder: str, save_s: float):
    """A training job's signal handling (trainer.StopSignals) without the training."""
    from atc_torchrl.errors import Interrupted
    from atc_torchrl.training.trainer import StopSignals

    folder = Path(folder)
    (folder / f"started-{name}").touch()
    with StopSignals() as s:
        while not s.signum:
            time.sleep(0.01)
        time.sleep(save_s)  # the phase ends; a second signal meanwhile would stop it without a checkpoint
        (folder / f"saved-{name}").touch()
    raise Interrupted(s.signum, f"{name}: interrupted, saved")


PARENT = """
import signal, sys
from atc_torchrl.errors import Interrupted
from atc_torchrl.experiments.pool import execute
from tests.test_pool import Task, stoppable_job

def terminated(signum, frame):
    raise Interrupted(signum, "terminated")

signal.signal(signal.SIGTERM, terminated)
tasks = [Task("quick", 0.0), Task("slow", 2.0), Task("queued", 0.0)]
try:
    execute(tasks, 2, lambda t: (stoppable_job, (t.name, sys.argv[1], t.save_s)), lambda t: None, {})
except Interrupted:
    sys.exit(143)
"""


def test_sigterm_lets_every_running_job_save_and_starts_no_queued_one(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"started-{n}").exists() for n in ("quick", "slow")):
        assert p.poll() is None and time.monotonic() < deadline, p.stderr.read() if p.poll() is not None else "slow start"
        time.sleep(0.1)
    os.kill(p.pid, signal.SIGTERM)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 143, stderr[-2000:]
    assert (tmp_path / "saved-quick").exists()
    assert (tmp_path / "saved-slow").exists(), f"the slow job was stopped before it saved: {stderr[-2000:]}"
    assert not (tmp_path / "started-queued").exists(), "a queued job started after the stop"


@pytest.mark.parametrize("exc", [errors.Interrupted(15, "interrupted by SIGTERM: saved last.pt"),
                                 errors.ConfigError("env.aircraft = 0"), errors.WorkerFailure("worker 1 died"),
                                 errors.TrainingDiverged("diverged"), errors.SimulatorError("episode 3"),
                                 errors.WriteError("disk full")])
def test_errors_survive_the_trip_from_a_worker(exc):
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is type(exc) and str(back) == str(exc) and getattr(back, "signum", None) == getattr(exc, "signum", None)


def test_a_stop_signal_mid_step_is_not_a_simulator_failure(monkeypatch):
    """The experiments' SIGTERM handler raises Interrupted wherever the main thread is, e.g. inside a BlueSky
    step of an evaluation: it must stop the command, not be reported as a failed episode (and go on)."""
    from atc_torchrl.envs import make_env

    env = make_env(num_envs=2, aircraft=3, compile=False)
    td = env.reset()
    td.set(("agents", "action"), td.get(("agents", "mask")).long())

    def stopped(_):
        raise errors.Interrupted(signal.SIGTERM, "terminated")

    monkeypatch.setattr(env, "_step_episodes", stopped)
    with pytest.raises(errors.Interrupted):
        env.step(td)


def finished_job(name: str, wait_s: float):
    from atc_torchrl.experiments.pool import Outcome

    time.sleep(wait_s)
    return Outcome(name, True, "finished")


def killed_job(name: str, wait_s: float):
    """A job the kernel kills mid-run (as the OOM killer does): no result, no exception."""
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_job_is_one_failure_and_the_others_go_on(project_log):
    """A job whose process dies is reported failed with the reason; the one beside it, the one queued after
    it and the one that waits for the finished job all run (a broken process pool used to end them all)."""
    from atc_torchrl.experiments.pool import execute

    tasks = [Task("killed", 0.0), Task("beside", 1.0), Task("queued", 0.0), Task("after", 0.0)]
    jobs = {"killed": killed_job}
    ok = execute(tasks, 2, lambda t: (jobs.get(t.name, finished_job), (t.name, t.save_s)),
                 lambda t: "beside" if t.name == "after" else None, {})
    assert ok == {"killed": False, "beside": True, "queued": True, "after": True}
    assert "killed: failed: its process was killed by SIGKILL (the kernel's OOM killer" in project_log.text
