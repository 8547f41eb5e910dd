"""Collection with TorchRL: in-process (workers = 0) or W synchronous worker processes (or Ray remote
collectors: ray_collect.py), each running one batched environment of E episodes; or, for the paper's
protocol, batches of E whole episodes (WholeEpisodes)."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
from dataclasses import asdict

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from atc_torchrl.envs import make_env
from atc_torchrl.errors import WorkerFailure
from atc_torchrl.utils.seeding import derive_seed


class EnvMaker:
    """A picklable constructor of one process's environment (for spawned worker processes; forked ones inherit it).

    In a worker it also seeds that process's torch RNG, which the policy's action sampling draws from, from
    the run seed and the worker index: runs with worker processes are reproducible. Workers ignore SIGINT:
    Ctrl-C reaches the whole process group, and the learner decides how the run ends (a final checkpoint).
    """

    def __init__(self, env_cfg: dict, num_envs: int, seed: int, worker: int | None = None, device="cpu"):
        self.env_cfg, self.num_envs, self.seed, self.worker, self.device = env_cfg, num_envs, seed, worker, device

    def __call__(self):
        if self.worker is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            torch.manual_seed(derive_seed(self.seed, f"train/{self.worker}/actions"))
        env_seed = derive_seed(self.seed, f"train/{self.worker or 0}")
        return make_env(num_envs=self.num_envs, seed=env_seed, device=self.device, **self.env_cfg)


def worker_start_method(method: str, simulator: str) -> str:
    """collector.start_method -> the multiprocessing start method of the collector's workers (auto: fork when
    that is safe here, spawn otherwise; CollectorConfig.start_method says why)."""
    if method != "auto":
        return method
    return "fork" if simulator == "vector" and not torch.cuda.is_initialized() else "spawn"


@contextlib.contextmanager
def start_method(method: str):
    """Processes started inside use `method`. TorchRL 0.14's MultiSyncCollector takes the process-wide start
    method (it has no argument for it), so set that for the collector's start and put the previous one back."""
    before = mp.get_start_method(allow_none=True)
    mp.set_start_method(method, force=True)
    try:
        yield
    finally:
        mp.set_start_method(before, force=True)


def make_collector(env_cfg, policy, workers: int, envs_per_worker: int, steps: int, seed: int,
                   whole_episodes: bool = False, backend: str = "local", ray_address: str | None = None,
                   ray_num_cpus: int | None = None, device="cpu", method: str = "auto"):
    """-> (collector, the in-process env whose episodes a checkpoint can carry, or None). A batch comes back
    as [workers * envs, steps], or [envs, longest episode] with whole_episodes; backend="ray" runs the
    workers as Ray remote collectors (ray_collect.py). device: the in-process env's (workers = 0; the
    policy is already there), and the batch's. method: collector.start_method of local workers."""
    env_cfg = env_cfg if isinstance(env_cfg, dict) else asdict(env_cfg)
    if whole_episodes:  # every batch starts fresh episodes: nothing in flight for a checkpoint to carry
        return WholeEpisodes(EnvMaker(env_cfg, envs_per_worker, seed, device=device)(), policy), None
    if workers == 0:
        env = EnvMaker(env_cfg, envs_per_worker, seed, device=device)()
        return Collector(
            env, policy, frames_per_batch=envs_per_worker * steps, total_frames=-1, auto_register_policy_transforms=False,
            track_traj_ids=False,  # unused here; its per-step "any trajectory ended?" is a host read on a GPU
            # a GPU: policy, env and the batch stay there (the CPU default casts nothing, as before)
            **({"device": torch.device(device)} if torch.device(device).type != "cpu" else {}),
        ), env
    makers = [EnvMaker(env_cfg, envs_per_worker, seed, worker=w) for w in range(workers)]
    if backend == "ray":
        from atc_torchrl.training.ray_collect import make_ray_collector

        return make_ray_collector(makers, policy, workers * envs_per_worker * steps, ray_address, ray_num_cpus), None
    # Spawned workers wait for their first weights for WEIGHT_SYNC_TIMEOUT s (torchrl 0.14: 60 s; a second
    # constant, TORCHRL_WEIGHT_SYNC_TIMEOUT, 120 s); 30 workers importing torch on 2 cores take longer than
    # that to start. Spawned workers read both when they import torchrl, after this process has set them
    # (forked ones start at once and keep this process's values).
    for var in ("WEIGHT_SYNC_TIMEOUT", "TORCHRL_WEIGHT_SYNC_TIMEOUT"):
        os.environ.setdefault(var, str(max(120, 30 * workers)))
    threads = torch.get_num_threads()
    with start_method(worker_start_method(method, env_cfg.get("simulator", "vector"))):
        collector = MultiSyncCollector(
            makers, policy, frames_per_batch=workers * envs_per_worker * steps, total_frames=-1,
            cat_results="stack", auto_register_policy_transforms=False,
        )
    torch.set_num_threads(threads)  # MultiSyncCollector lowers the learner's thread count; set it back
    return collector, None


class WholeEpisodes:
    """The paper's collection: each batch holds E whole episodes, started together and played to their end.

    TorchRL's collectors cut fixed-size batches and restart each episode as it ends; batches of whole
    episodes have a length known only at their end, so this is the project's one collection loop of its own.
    An episode that ends before the others waits: its later steps have no active aircraft (nothing is trained
    on them) and its end is not repeated (their done flags are cleared), so it is recorded once.
    """

    procs: list = []  # no worker processes (dead_workers)

    def __init__(self, env, policy):
        self.env, self.policy = env, policy

    def __iter__(self):
        while True:
            yield self.rollout()

    @torch.no_grad()
    def rollout(self):
        env = self.env
        td = env.reset()
        ended = torch.zeros(env.num_envs, 1, dtype=torch.bool, device=env.device)
        steps = []
        # On a GPU "have all ended?" is a host read: asked every 8 steps (the extra steps of ended episodes have
        # no active aircraft and no done flags, so they train nothing and record nothing).
        every = 8 if env.device.type == "cuda" else 1
        with set_exploration_type(ExplorationType.RANDOM):  # sample actions, as torchrl's collectors do
            for t in range(env.max_steps):
                td = env.step(self.policy(td))
                nxt = td.get("next")
                for key in ("done", "terminated", "truncated"):
                    nxt.set(key, nxt.get(key) & ~ended)
                ended = ended | nxt.get("done")
                steps.append(td)
                if (t + 1) % every == 0 and bool(ended.all()):
                    break
                td = step_mdp(td, keep_other=False, reward_keys=env.reward_keys, done_keys=env.done_keys,
                              action_keys=env.action_keys)
        return torch.stack(steps, dim=1).contiguous()

    def reset(self):
        pass

    def update_policy_weights_(self):  # the policy is the learner's own module
        pass

    def shutdown(self, raise_on_error: bool = True):
        pass


def batches(collector, failure_file):
    """The collector's batches; a failed worker is raised as WorkerFailure with one clear message: its own
    (episode, seed, cause) when it left one, else which worker died and how (e.g. killed by the OOM killer)."""
    it = iter(collector)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except Exception as exc:
            failure = worker_failure(collector, failure_file)
            if failure:
                raise WorkerFailure(f"collection failed: {failure}") from exc
            raise
        yield batch


def sync_weights(collector, failure_file=None):
    """Send the learner's new weights to the workers (in-process: nothing to send).

    torchrl 0.14's shared-memory weight sync then waits for every worker's acknowledgement with no timeout,
    so a worker that died while the learner was updating (workers idle, e.g. killed by the OOM killer) would
    hang the run for ever: such a worker is a WorkerFailure here, before that wait."""
    failure = worker_failure(collector, failure_file)
    if failure:
        raise WorkerFailure(f"collection failed: {failure}")
    collector.update_policy_weights_()


def worker_failure(collector, failure_file) -> str:
    """A failed worker's own message (episode, seed, cause) when it left one, else which workers died and
    how; "" when every worker is alive."""
    if failure_file is not None and failure_file.is_file() and failure_file.read_text().strip():
        return failure_file.read_text().strip()
    return dead_workers(collector)


def dead_workers(collector) -> str:
    """A description of the worker processes that are no longer alive ("" if none, or no workers)."""
    procs = getattr(collector, "procs", None) or []
    gone = []
    for w, p in enumerate(procs):
        try:
            code = p.exitcode
        except ValueError:  # closed: once one worker has died, torchrl terminates and closes the others
            continue
        if code is not None and code != 0:
            how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
            gone.append(f"worker {w} (pid {p.pid}) {how}")
    if not gone:
        return ""
    hint = " (SIGKILL from outside: often the OOM killer; fewer workers or episodes per worker need less memory)"
    return "; ".join(gone) + (hint if any("SIGKILL" in g for g in gone) else "")
