"""Collection on Ray (collector.backend=ray): W remote collectors, each a TorchRL Collector over one batched
environment of E episodes (or, with env.simulator=bluesky, one BlueSky episode), driven synchronously by
TorchRL's RayCollector. A batch comes back as [W, E, T], the layout of the MultiSyncCollector path, and each
remote collector keeps its episodes running across batches (GAE bootstraps across the cuts as there).

Ray is an optional extra (`pip install -e ".[ray]"`): it is imported only when this backend is chosen."""

from __future__ import annotations

import functools
import os
import socket

from torchrl.collectors import Collector

from atc_torchrl.errors import ConfigError, WorkerFailure

RAY_PIP = 'pip install -e ".[ray]"  (or: pip install "ray[client]==2.40.0")'
CONNECT_TIMEOUT_S = 5.0  # an unreachable address: Ray itself retries for minutes before it gives up
PROBE_TIMEOUT_S = 10.0  # a live remote collector answers a liveness probe within this


class RemoteCollector(Collector):
    """The Collector each Ray actor runs. Ray names an actor's log lines by its repr: Collector's spans the
    whole policy, printed to the driver's log as each actor starts."""

    def print_remote_collector_info(self):
        pass

    def __repr__(self) -> str:
        return "RemoteCollector"


def import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(f"collector.backend=ray needs Ray, which is not installed: {RAY_PIP}") from None
    return ray


def start_ray(address: str | None, num_cpus: int | None, workers: int) -> bool:
    """Connect to the cluster at `address`, or start a local Ray (null) -> whether this run started it."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    quiet = dict(logging_level="warning", log_to_driver=True)
    if address is None:
        cpus = num_cpus or max(os.cpu_count() or 1, workers)
        if cpus < workers:
            raise ConfigError(
                f"collector.ray_num_cpus={cpus} < collector.workers={workers}: each remote collector takes one "
                f"CPU of the local Ray; set collector.ray_num_cpus>={workers} (or fewer workers)"
            )
        ray.init(num_cpus=cpus, include_dashboard=False, **quiet)
        return True
    check_reachable(address)
    try:
        ray.init(address=address, **quiet)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"collector.ray_address={address}: could not join that Ray cluster ({first})") from None
    return False


def check_reachable(address: str):
    """host:port (or ray://host:port) must accept a TCP connection: fail in seconds, not Ray's minutes."""
    if address == "auto":
        return  # Ray finds the local cluster itself, and says at once when there is none
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"collector.ray_address={address}: no Ray cluster answers there ({exc}); start one with "
            "`ray start --head` and pass its address, or set collector.ray_address=null for a local Ray"
        ) from None


def make_ray_collector(makers, policy, frames_per_batch: int, address: str | None, num_cpus: int | None):
    owns = start_ray(address, num_cpus, len(makers))
    try:
        return ray_collection_class()(makers, policy, frames_per_batch, owns)
    except BaseException:
        if owns:
            import_ray().shutdown()
        raise


@functools.cache
def ray_collection_class():
    from torchrl.collectors.distributed import RayCollector

    class RayCollection(RayCollector):
        """RayCollector with the project's failure reporting: a remote collector lost (its process killed,
        its node gone) or failed (its environment raised) is one WorkerFailure line that names it.

        A lost collector is not replaced: torchrl's RayWeightSyncScheme connects its collectors once, and a
        restarted actor would have no weight receiver. The run stops with its last checkpoint; resume=
        continues it on a fresh set of collectors."""

        procs: list = []  # no local worker processes (collect.dead_workers)

        def __init__(self, makers, policy, frames_per_batch, owns_ray):
            self._owns_ray = owns_ray
            super().__init__(
                makers, policy, frames_per_batch=frames_per_batch, total_frames=float("inf"), sync=True,
                collector_class=RemoteCollector, collector_kwargs={"auto_register_policy_transforms": False},
                remote_configs={"num_cpus": 1, "memory": None},  # torchrl's default asks 2 GiB of each worker
            )
            self.update_policy_weights_()  # the first weights: the collectors play the learner's policy

        def iterator(self):
            try:
                yield from super().iterator()
            except Exception as exc:
                raise WorkerFailure(f"collection failed: {self.describe(exc)}") from exc

        def update_policy_weights_(self, *args, **kwargs):
            lost = self.lost_workers()  # a dead peer would block the weight broadcast
            if lost:
                raise WorkerFailure(f"collection failed: {lost}")
            return super().update_policy_weights_(*args, **kwargs)

        def lost_workers(self) -> str:
            """The remote collectors that no longer answer ("" if all do)."""
            ray = import_ray()
            gone = []
            for i, actor in enumerate(self.remote_collectors):
                try:
                    ray.get(actor.__ray_ready__.remote(), timeout=PROBE_TIMEOUT_S)
                except Exception as exc:
                    gone.append(f"{self.name(i)} lost ({one_line(exc)})")
            return "; ".join(gone)

        def describe(self, exc) -> str:
            ray = import_ray()
            ids = {a._actor_id.hex(): i for i, a in enumerate(self.remote_collectors)}
            if isinstance(exc, ray.exceptions.RayActorError):
                i = ids.get(exc.actor_id) if getattr(exc, "actor_id", None) else None
                who = self.name(i) if i is not None else "a Ray remote collector"
                return f"{who} lost ({one_line(exc)})"
            if isinstance(exc, ray.exceptions.RayTaskError):
                cause = exc.cause if isinstance(exc.cause, BaseException) else exc
                return f"a Ray remote collector raised {type(cause).__name__}: {one_line(cause)}"
            return self.lost_workers() or one_line(exc)

        def name(self, i: int) -> str:
            return f"ray collector {i} (actor {self.remote_collectors[i]._actor_id.hex()[:12]})"

        def shutdown(self, raise_on_error: bool = True, timeout: float | None = None):
            if getattr(self, "_stopped", False):
                return
            self._stopped = True
            try:
                super().shutdown(timeout=timeout, shutdown_ray=self._owns_ray)
            except Exception:
                if raise_on_error:
                    raise

    return RayCollection


def one_line(exc) -> str:
    """Ray's multi-line reports as their first meaningful line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__

