"""Simulator throughput: random-policy rollouts of case A (30 aircraft) for E = 1, 64, 1024 episodes at once.

    python scripts/benchmark_env.py [--sizes 1,64,1024] [--no-compile]
An agent-step is one decision of one active aircraft. Each size runs until E episodes have finished (at
least one full episode per environment), after a warm-up that also triggers torch.compile. Prints a table
on stderr and the JSON line on stdout (also runs/benchmark_env/result.json).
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


def measure(num_envs: int, compile: bool, case: str, aircraft: int) -> dict:
    env = make_env(case, num_envs=num_envs, aircraft=aircraft, seed=0, compile=compile)
    policy = RandomPolicy(seed=0)
    t0 = time.perf_counter()
    play(env, policy, episodes=1, progress=False)  # warm-up (and compile)
    warm = time.perf_counter() - t0
    r = play(env, policy, episodes=num_envs, progress=False)
    return {
        "num_envs": num_envs,
        "compile": compile,
        "agent_steps_per_s": round(r["agent_steps"] / r["wall_s"]),
        "episodes_per_s": round(num_envs / r["wall_s"], 3),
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
    p.add_argument("--out", default="runs/benchmark_env")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(a.threads)
    rows = []
    for e in (int(x) for x in a.sizes.split(",")):
        modes = [False] if a.no_compile else ([False, True] if e == 1 else [True])
        for c in modes:
            row = measure(e, c, a.case, a.aircraft)
            rows.append(row)
            log.info(
                "E=%5d compile=%-5s %10d agent-steps/s %8.2f episodes/s (%d agent-steps in %.1f s)",
                e, c, row["agent_steps_per_s"], row["episodes_per_s"], row["agent_steps"], row["wall_s"],
            )
    emit_result({"case": a.case, "aircraft": a.aircraft, "threads": a.threads, "results": rows}, a.out)


if __name__ == "__main__":
    main()
