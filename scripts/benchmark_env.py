"""Simulator throughput: active-aircraft decisions per second over whole episodes, random policy.

    python scripts/benchmark_env.py [--sizes 30,1024] [--bluesky-episodes 2] [--threads N] [--no-compile]
    python scripts/benchmark_env.py --device cuda --sizes 1024,4096,16384,65536 --backends vector

The fast backend runs each size E from a fresh reset until max(E, 128) episodes have finished (every
environment at least one whole episode, so the traffic ramps up, holds and thins out as in training); BlueSky flies one episode per
process (E = 1) for --bluesky-episodes episodes. An agent-step is one decision of one active aircraft (the
slot mask before the step). Each size first runs one untimed round and compiles every graph it can use
(env.precompile), so no compile falls inside the timing. The rate is per wall second; per CPU second of this
process is given beside it, since the machine may be shared (the load average is reported with each row).
Prints a table with the ratios to BlueSky on stderr and the JSON line on stdout (also <out>/result.json).

--device cuda: the fast backend on the GPU (its sync-free path, env.sync_free) with a random policy drawn on
the GPU; the loop reads its counters on the host every CHECK_EVERY steps only, and synchronises before each
clock reading, so the rate is the device's, not the round trips'.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from atc_torchrl import make_env
from atc_torchrl.models import RandomPolicy
from atc_torchrl.utils.hardware import synchronize
from atc_torchrl.utils.report import emit_result, setup_logging

TARGETS = {30: 250_000, 1024: 1_000_000}  # agent-steps/s asked for (issue "Training at the machine's limit")
MIN_EPISODES = 128  # a small batch runs several rounds of whole episodes: one round of E = 30 lasts ~1 s
CHECK_EVERY = 16  # on a GPU: steps between host reads of the episode count (each read waits for the queue)


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class DevicePolicy:
    """Uniform random actions drawn on the env's device (RandomPolicy draws on the CPU: a copy per step)."""

    def __init__(self, seed: int, device):
        self.generator = torch.Generator(device=device).manual_seed(seed)

    def __call__(self, td):
        mask = td.get(("agents", "mask"))
        td.set(("agents", "action"), torch.randint(0, 3, mask.shape, device=mask.device, generator=self.generator))
        return td


def whole_episodes(env, policy, episodes: int) -> dict:
    """From a fresh reset until `episodes` episodes have finished; the timed loop is policy + step only."""
    td = env.reset()
    dev = env.device
    every = CHECK_EVERY if dev.type == "cuda" else 1
    agent_steps = torch.zeros((), dtype=torch.long, device=dev)
    finished = torch.zeros((), dtype=torch.long, device=dev)
    steps = 0
    load = os.getloadavg()[0]
    synchronize(dev)
    t0, c0 = time.perf_counter(), time.process_time()
    while steps % every or int(finished) < episodes:
        td = policy(td)
        agent_steps += td.get(("agents", "mask")).sum()
        out, td = env.step_and_maybe_reset(td)
        finished += out.get(("next", "done")).sum()
        steps += 1
    synchronize(dev)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    agent_steps, finished = int(agent_steps), int(finished)
    return {"agent_steps": agent_steps, "steps": steps, "episodes": finished, "wall_s": wall, "cpu_s": cpu,
            "load_before": round(load, 2), "load_after": round(os.getloadavg()[0], 2)}


def measure(num_envs: int, compile_: bool, case: str, aircraft: int, backend: str, episodes: int | None,
            device: str = "cpu") -> dict:
    t0 = time.perf_counter()
    env = make_env(case, num_envs=num_envs, aircraft=aircraft, seed=0, simulator=backend,
                   compile="auto" if compile_ else False, device=device if backend == "vector" else "cpu")
    policy = (lambda seed: DevicePolicy(seed, env.device)) if env.device.type == "cuda" else (lambda seed: RandomPolicy(seed=seed))
    compile_s = env.precompile() if backend == "vector" else 0.0
    episodes = episodes or max(num_envs, MIN_EPISODES if backend == "vector" else 1)
    # untimed: the first calls, the graphs of resets of some episodes (BlueSky: its first episode)
    whole_episodes(env, policy(1), 1 if backend == "bluesky" else episodes)
    warmup = time.perf_counter() - t0
    r = whole_episodes(env, policy(0), episodes)
    env.close()
    return {
        "backend": backend,
        "device": str(env.device),
        "num_envs": num_envs,
        "compiled": bool(getattr(env, "compiled", False)),
        "agent_steps_per_s": round(r["agent_steps"] / r["wall_s"]),
        "agent_steps_per_cpu_s": round(r["agent_steps"] / max(r["cpu_s"], 1e-9)),
        "ms_per_step": round(1000 * r["wall_s"] / r["steps"], 3),
        "active_per_step": round(r["agent_steps"] / r["steps"], 1),
        "episodes_per_s": round(r["episodes"] / r["wall_s"], 3),
        **{k: r[k] for k in ("agent_steps", "steps", "episodes", "load_before", "load_after")},
        "wall_s": round(r["wall_s"], 2),
        "warmup_s": round(warmup, 1),
        "compile_s": round(compile_s, 1),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="30,1024", help="episodes per process for the fast backend, comma-separated")
    p.add_argument("--case", default="A")
    p.add_argument("--aircraft", type=int, default=30)
    p.add_argument("--threads", type=int, default=os.cpu_count(),
                   help="torch threads (default: every core; on a machine that others load, use 1: the compiled "
                        "kernels' OpenMP threads wait for each other; docs/benchmarks.md)")
    p.add_argument("--no-compile", action="store_true", help="eager only (default: compiled where env.compile=auto "
                                                             "compiles, E >= 16)")
    p.add_argument("--backends", default="vector,bluesky", help="vector, bluesky or both")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"episodes timed per fast size (default: E, at least {MIN_EPISODES})")
    p.add_argument("--bluesky-episodes", type=int, default=2, help="episodes timed in BlueSky (one at a time)")
    p.add_argument("--device", default="cpu", help="the fast backend's device: cpu or cuda (BlueSky runs on the CPU)")
    p.add_argument("--out", default="runs/benchmark_env")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(a.threads)
    backends = a.backends.split(",")
    runs = [("vector", int(x)) for x in a.sizes.split(",")] if "vector" in backends else []
    runs += [("bluesky", 1)] if "bluesky" in backends else []
    cpu = cpu_model()
    if a.device != "cpu":
        from atc_torchrl.config import require_device

        require_device(a.device)
        log.info("GPU: %s", torch.cuda.get_device_name(torch.device(a.device)))
    log.info("%s, %d cores, %d torch thread(s); load average %.2f", cpu, os.cpu_count(), a.threads, os.getloadavg()[0])
    rows = []
    for backend, e in runs:
        row = measure(e, not a.no_compile, a.case, a.aircraft, backend,
                      a.bluesky_episodes if backend == "bluesky" else a.episodes, a.device)
        rows.append(row)
        log.info(
            "%-7s E=%5d compiled=%-5s %10d agent-steps/s (%d per CPU-s) %7.2f ms/step %7.1f active/step, "
            "%d episodes in %.1f s, load %.2f -> %.2f",
            backend, e, row["compiled"], row["agent_steps_per_s"], row["agent_steps_per_cpu_s"], row["ms_per_step"],
            row["active_per_step"], row["episodes"], row["wall_s"], row["load_before"], row["load_after"],
        )
    result = {"case": a.case, "aircraft": a.aircraft, "threads": a.threads, "cpu": cpu, "cores": os.cpu_count(),
              "device": a.device, "gpu": torch.cuda.get_device_name(torch.device(a.device)) if a.device != "cpu" else None,
              "load_average": [round(x, 2) for x in os.getloadavg()], "results": rows}
    blue = next((r["agent_steps_per_s"] for r in rows if r["backend"] == "bluesky"), None)
    for r in rows:
        if r["backend"] != "vector":
            continue
        e = r["num_envs"]
        if blue:
            result[f"ratio_vector_e{e}_to_bluesky"] = round(r["agent_steps_per_s"] / blue, 1)
            log.info("vector E=%d / BlueSky E=1: %.1fx", e, r["agent_steps_per_s"] / blue)
        if e in TARGETS and a.device == "cpu":
            met = r["agent_steps_per_s"] >= TARGETS[e]
            result[f"target_e{e}"] = {"agent_steps_per_s": TARGETS[e], "met": met}
            log.info("E=%d: %s the target of %d agent-steps/s", e, "meets" if met else "misses", TARGETS[e])
    emit_result(result, a.out)


if __name__ == "__main__":
    main()
