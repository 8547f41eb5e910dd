"""Collection scaling in one run: episodes/s of the training collectors, untrained policy, case A.

    python scripts/benchmark_collection.py [--episodes 8] [--steps 128] [--iterations 4] [--workers 1,2,4]
                                           [--start-methods fork,spawn] [--ray-workers 2] [--aircraft 10] [--no-ray]

Each setup collects the same batch, --episodes episode streams of --steps decisions: in-process batching
(collector.workers=0), W worker processes of episodes / W each (MultiSyncCollector), started by each of
--start-methods (collector.start_method: the start-up column shows what forking saves), and W Ray remote
collectors on a local Ray (collector.backend=ray; skipped without the ray extra). After one untimed batch
(worker start-up, first weights) it times --iterations batches, each followed by the weight sync training
does. Episodes/s counts episodes that ended inside the timed batches; env-steps/s (one step of one episode
stream) does not depend on where the cuts fall. Ratios are to in-process. Rows go to stderr, the JSON to
stdout (and <out>/result.json); the load average is reported, since the machine may be shared.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from dataclasses import asdict

import torch

from atc_torchrl.config import START_METHODS
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.models import make_actor_critic
from atc_torchrl.training.collect import make_collector, sync_weights
from atc_torchrl.utils.report import emit_result, setup_logging


def time_setup(env_cfg, actor, workers, episodes, steps, iterations, backend="local", method="auto"):
    t0 = time.perf_counter()
    collector, _ = make_collector(env_cfg, actor, workers, episodes // max(workers, 1), steps, seed=0,
                                  backend=backend, method=method)
    try:
        it = iter(collector)
        next(it)  # untimed: start-up and the first batch
        sync_weights(collector)
        start_s = time.perf_counter() - t0
        ended = frames = 0
        cpu0, t1 = time.process_time(), time.perf_counter()
        for _ in range(iterations):
            batch = next(it)
            ended += int(batch.get(("next", "done")).sum())
            frames += batch.numel()
            sync_weights(collector)
        wall = time.perf_counter() - t1
        cpu = time.process_time() - cpu0
    finally:
        collector.shutdown()
    return {"episodes": ended, "env_steps": frames, "wall_s": round(wall, 3), "learner_cpu_s": round(cpu, 3),
            "start_s": round(start_s, 2), "episodes_per_s": ended / wall, "env_steps_per_s": frames / wall}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", default="A")
    p.add_argument("--aircraft", type=int, default=10)
    p.add_argument("--episodes", type=int, default=8, help="episode streams per batch (divisible by each W)")
    p.add_argument("--steps", type=int, default=128, help="decisions per stream per batch")
    p.add_argument("--iterations", type=int, default=4, help="timed batches per setup")
    p.add_argument("--workers", default="1,2,4", help="worker-process counts (MultiSyncCollector)")
    p.add_argument("--start-methods", default="fork,spawn", help="collector.start_method of the worker rows")
    p.add_argument("--ray-workers", type=int, default=2, help="Ray remote collectors")
    p.add_argument("--no-ray", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="the learner's torch threads")
    p.add_argument("--out", default="runs/benchmark_collection")
    a = p.parse_args(argv)
    log = setup_logging()
    torch.set_num_threads(a.threads)
    env_cfg = asdict(EnvConfig(case=a.case, aircraft=a.aircraft, compile=False))
    actor, _ = make_actor_critic("d2mav_a")
    methods = a.start_methods.split(",")
    if set(methods) - set(START_METHODS):
        raise SystemExit(f"error: --start-methods {a.start_methods}: choose among {', '.join(START_METHODS)}")
    setups = [("in-process", 0, "local", "auto")] + [(f"{w} worker processes, {m}", w, "local", m)
                                                    for w in map(int, a.workers.split(","))
                                                    for m in methods]
    if a.no_ray:
        pass
    elif importlib.util.find_spec("ray") is None:
        log.info("Ray rows skipped: the ray extra is not installed (pip install -e \".[ray]\")")
    else:
        setups.append((f"ray, {a.ray_workers} remote collectors", a.ray_workers, "ray", "auto"))
    load = os.getloadavg()[0]
    log.info("case %s, %d aircraft, %d streams x %d steps a batch, %d timed batches; %d cores, load %.2f",
             a.case, a.aircraft, a.episodes, a.steps, a.iterations, os.cpu_count(), load)
    rows = []
    for name, workers, backend, method in setups:
        if a.episodes % max(workers, 1):
            raise SystemExit(f"error: --episodes {a.episodes} is not divisible by {workers} workers")
        row = {"setup": name, "workers": workers, "backend": backend, "start_method": method,
               **time_setup(env_cfg, actor, workers, a.episodes, a.steps, a.iterations, backend, method)}
        rows.append(row)
    base = rows[0]
    log.info("%-30s %10s %8s %12s %8s %8s", "setup", "episodes/s", "ratio", "env-steps/s", "ratio", "start s")
    for r in rows:
        r["episodes_ratio"] = r["episodes_per_s"] / base["episodes_per_s"] if base["episodes_per_s"] else None
        r["env_steps_ratio"] = r["env_steps_per_s"] / base["env_steps_per_s"]
        log.info("%-30s %10.2f %8s %12.0f %8.2f %8.1f", r["setup"], r["episodes_per_s"],
                 f"{r['episodes_ratio']:.2f}" if r["episodes_ratio"] is not None else "-", r["env_steps_per_s"],
                 r["env_steps_ratio"], r["start_s"])
    result = {"case": a.case, "aircraft": a.aircraft, "streams": a.episodes, "steps": a.steps,
              "iterations": a.iterations, "cores": os.cpu_count(), "load_before": round(load, 2),
              "load_after": round(os.getloadavg()[0], 2), "results": rows}
    emit_result(result, a.out)


if __name__ == "__main__":
    main()
