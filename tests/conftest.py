"""Shared test settings and session fixtures: one thread (the machine has two shared cores; small tensors gain
nothing from more), put back after every test; idle OpenMP threads that sleep; `-n 2 --dist loadfile` handing
out the slowest files first; and the one tiny trained checkpoint that the evaluation, replay and fault tests
share."""

import logging
import os
import shutil
from pathlib import Path

import pytest

# Idle OpenMP threads sleep instead of spinning (read when torch loads libgomp: before `import torch`; spawned
# children inherit it). A test that runs torch with 2 threads (experiments --threads 2, or its default for
# --jobs 1) shares the 2 cores with the other xdist worker: spinning, a 1-iteration tiny job took 12 s, not 3.
# It changes no result, only how idle threads wait.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from filelock import FileLock  # noqa: E402

torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # check_env_specs logs a success line at INFO

ROOT = Path(__file__).resolve().parents[1]
# The shared checkpoint's run: a 1-iteration run of a tiny network (case A, 4 aircraft, short arrivals, 4 episode
# streams of 16 steps, seed 3), no final evaluation, no selection, no compile. To resume from it, compose a
# config with the same model and env settings (tests/test_training.py's TINY plus env.aircraft=4).
TINY_CHECKPOINT = [
    "model.enc_dim=16", "model.hidden_dim=32", "env.aircraft=4", "env.arrival_min_s=36", "env.arrival_max_s=60",
    "env.compile=false", "collector.parallel_episodes=4", "collector.steps=16", "train.iterations=1",
    "train.episodes=null", "train.eval_episodes=0", "checkpoint.select_episodes=0", "logger.wandb.enabled=false",
    "threads=1", "seed=3",
]


def compose_config(overrides) -> dict:
    """conf/config.yaml with these Hydra overrides, resolved to a plain dict (what train() takes)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return OmegaConf.to_container(compose("config", overrides=list(overrides)), resolve=True)


# Rough seconds of the slowest files (2-core AMD EPYC, nothing else running; test_inference with a cold compile
# cache, as on a new clone). `-n 2 --dist loadfile` hands each worker whole files, by default those with the
# most tests first: a slow file of few tests (test_learning: 1, test_inference: 7) came last, the other worker
# idle. The longest first packs both workers to within seconds. Unlisted files follow in xdist's order; a stale
# figure only packs less well.
FILE_SECONDS = {
    "test_bluesky.py": 65, "test_evaluate.py": 44, "test_inference.py": 40, "test_experiments.py": 36,
    "test_faults_signals.py": 36, "test_training.py": 33, "test_sweeps.py": 22, "test_pool.py": 20,
    "test_replay.py": 20, "test_benchmark.py": 18, "test_faults_inprocess.py": 17, "test_learning.py": 11,
    "test_env_episodes.py": 11, "test_imitation.py": 9, "test_env_properties.py": 8, "test_scripted.py": 8, "test_advisory_levers.py": 7,
}


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """--dist loadfile, its files handed out longest first (FILE_SECONDS); None: xdist's own scheduler."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class LongestFirst(LoadFileScheduling):
        def _assign_work_unit(self, node):
            queue = getattr(self, "workqueue", None)  # xdist's internals: where they differ, its own order
            if not getattr(self, "_sorted", False) and isinstance(queue, dict):  # the first assignment
                self._sorted = True
                units = sorted(self.workqueue.items(), key=lambda u: -FILE_SECONDS.get(Path(u[0]).name, 0))
                self.workqueue.clear()
                self.workqueue.update(units)  # a stable sort: ties keep xdist's order
            super()._assign_work_unit(node)

    return LongestFirst(config, log)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Each test leaves torch at one thread: train() keeps its run's `threads` (experiments' jobs: 2), and
    the tests that followed in that worker ran with 2 threads (test_device's collection test 7x slower)."""
    yield
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """checkpoints/last.pt of the TINY_CHECKPOINT run, trained in-process once per test run: the first xdist
    worker to ask builds it under a file lock in the run's shared temporary folder, the others load the same
    file. Shared: read it, never write into its folder (copy it first: tiny_run)."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # parent: shared by the run's workers
    run_dir = shared / "tiny_checkpoint_run"
    last = run_dir / "checkpoints" / "last.pt"
    with FileLock(str(shared / "tiny_checkpoint.lock")):
        if not (run_dir / "done").is_file():
            from atc_torchrl.training.trainer import train

            shutil.rmtree(run_dir, ignore_errors=True)  # a build interrupted in an earlier session of this worker
            train(compose_config(TINY_CHECKPOINT), run_dir)
            torch.set_num_threads(1)
            assert last.is_file(), f"the tiny run wrote no {last}"
            (run_dir / "done").write_text("")
    return last


@pytest.fixture
def tiny_run(tiny_checkpoint, tmp_path) -> Path:
    """A private copy of the tiny checkpoint's run folder (config, logs, checkpoints) under this test's
    tmp_path: -> its checkpoints/last.pt, for tests that write next to the checkpoint or change it."""
    run_dir = tmp_path / "tiny_run"
    shutil.copytree(tiny_checkpoint.parent.parent, run_dir, ignore=shutil.ignore_patterns("done"))
    return run_dir / "checkpoints" / "last.pt"


@pytest.fixture
def project_log(caplog):
    """caplog listening to the project's logger for the whole test, at INFO: that logger does not propagate
    (utils/report.py gives it a stderr handler of its own), so caplog's root handler never sees it."""
    log = logging.getLogger("atc_torchrl")
    level, propagate = log.level, log.propagate
    log.setLevel(logging.INFO)  # not the bare attribute: setLevel also clears the logger's cached isEnabledFor
    log.propagate = False  # before any command set the logger up it propagates: caplog would see each record twice
    log.addHandler(caplog.handler)
    yield caplog
    log.removeHandler(caplog.handler)
    log.setLevel(level)
    log.propagate = propagate

