"""Simulator throughput of both backends: random-policy rollouts of case A (30 aircraft).

    python scripts/benchmark_env.py [--sizes 1,64,1024] [--no-compile] [--backends vector,bluesky]
The fast backend runs E = 1, 64, 1024 episodes at once; BlueSky runs one episode per process (E = 1), for
--bluesky-episodes episodes. An agent-step is one decision of one active aircraft. Each size runs until E
episodes have finished (at least one full episode per environment), after a warm-up that also triggers
torch.compile. Prints a table with the speed ratios between the backends on stderr and the JSON line on
stdout (also runs/benchmark_env/result.json).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from atc_torchrl import make_env
from atc_torchrl.evaluation.rollout import play
from atc_torchrl.models import RandomPolicy
from atc_torchrl.utils.report import emit_result, setup_logging


def measure(num_envs: int, compile: bool, case: str, aircraft: int, backend: str = "vector", episodes=None) -> dict:
    env = make_env(case, num_envs=num_envs, aircraft=aircraft, seed=0, compile=compile, simulator=backend)
    policy = RandomPolicy(seed=0)
    t0 = time.perf_counter()
    play(env, policy, episodes=1, progress=False)  # warm-up (and compile)
    warm = time.perf_counter() - t0
    episodes = episodes or num_envs
    r = play(env, policy, episodes=episodes, progress=False)
    reset_ms = None
    if backend == "bluesky":  # a new episode mid-run: delete the traffic, draw and create the next (no re-init)
        times = []
        for _ in range(3):
            td = env.reset()
            for _ in range(60):
                td = env.step(policy(td))["next"]
            t1 = time.perf_counter()
            env.reset()
            times.append(time.perf_counter() - t1)
        reset_ms = round(1000 * sum(times) / len(times), 1)
    return {
        "backend": backend,
        "reset_ms": reset_ms,
        "num_envs": num_envs,
        "compile": compile,
        "agent_steps_per_s": round(r["agent_steps"] / r["wall_s"]),
        "episodes_per_s": round(episodes / r["wall_s"], 3),
        "agent_steps": r["agent_steps"],
        "wall_s": round(r["wall_s"], 2),
        "warmup_s": round(warm, 1),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1,64,1024")
    p.add_argument("--case", default="A")
    p.add_argument("--aircraft", type=int, default=30)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--no-compile", action="store_true", help="eager only (default: compiled, and eager for E=1)")
    p.add_argument("--backends", default="vector,bluesky", help="vector, bluesky or both")
    p.add_argument("--bluesky-episodes", type=int, default=2, help="episodes timed in BlueSky (one at a time)")
    p.add_argument("--out", default="runs/benchmark_env")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(a.threads)
    backends = a.backends.split(",")
    runs = []
    if "vector" in backends:
        for e in (int(x) for x in a.sizes.split(",")):
            runs += [("vector", e, c) for c in ([False] if a.no_compile else ([False, True] if e == 1 else [True]))]
    if "bluesky" in backends:
        runs.append(("bluesky", 1, False))
    rows = []
    for backend, e, c in runs:
        row = measure(e, c, a.case, a.aircraft, backend, a.bluesky_episodes if backend == "bluesky" else None)
        rows.append(row)
        log.info(
            "%-7s E=%5d compile=%-5s %10d agent-steps/s %8.2f episodes/s (%d agent-steps in %.1f s)",
            backend, e, c, row["agent_steps_per_s"], row["episodes_per_s"], row["agent_steps"], row["wall_s"],
        )
        if row["reset_ms"] is not None:
            log.info("bluesky episode reset (mid-episode, 60 steps in): %.1f ms", row["reset_ms"])
    result = {"case": a.case, "aircraft": a.aircraft, "threads": a.threads, "results": rows}
    blue = [r for r in rows if r["backend"] == "bluesky"]
    vec = [r for r in rows if r["backend"] == "vector"]
    if blue and vec:
        b = blue[0]["agent_steps_per_s"]
        one = max((r["agent_steps_per_s"] for r in vec if r["num_envs"] == 1), default=None)
        best = max(vec, key=lambda r: r["agent_steps_per_s"])
        result["ratio_vector_e1_to_bluesky"] = round(one / b, 1) if one else None
        result["ratio_vector_best_to_bluesky"] = round(best["agent_steps_per_s"] / b, 1)
        if one:
            log.info("vector / BlueSky, one episode per process each: %.1fx", one / b)
        log.info("vector at its best (E=%d) / BlueSky: %.1fx", best["num_envs"], best["agent_steps_per_s"] / b)
    emit_result(result, a.out)


if __name__ == "__main__":
    main()
