"""Page faults and system time per compiled env step, with glibc's default heap thresholds and with freed
memory kept in the heap (atc_torchrl/utils/memory.py), for the batch sizes given: what RETAIN_MIN_ENVS in
envs/atc_env.py rests on. Each (mode, size) runs in a fresh process, since the setting is per process.

    python scripts/heap_faults.py --sizes 30,256,1024 --steps 300
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time


def measure(mode: str, n: int, steps: int, case: str) -> str:
    import torch

    import atc_torchrl.envs.atc_env as atc_env
    from atc_torchrl import make_env
    from atc_torchrl.models import RandomPolicy
    from atc_torchrl.utils.memory import retain_freed_memory

    torch.set_num_threads(1)
    atc_env.RETAIN_MIN_ENVS = 1 << 62  # this script decides, not the env
    if mode == "kept":
        retain_freed_memory()
    env = make_env(case, num_envs=n, aircraft=30, compile=True, seed=0)
    env.precompile()
    policy = RandomPolicy(seed=0)
    td = env.reset()
    for _ in range(50):  # past the first arrivals and the allocator's warm-up
        td = policy(td)
        _, td = env.step_and_maybe_reset(td)
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        td = policy(td)
        _, td = env.step_and_maybe_reset(td)
    r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    per = 1e3 / steps
    return (f"| {n} | {mode} | {(r1.ru_minflt - r0.ru_minflt) / steps:.0f} | {(r1.ru_stime - r0.ru_stime) * per:.2f} | "
            f"{(r1.ru_utime - r0.ru_utime) * per:.2f} | {(t1 - t0) * per:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="30,256,1024")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--case", default="A")
    ap.add_argument("--one", nargs=2, metavar=("MODE", "SIZE"), help=argparse.SUPPRESS)  # a child's run
    args = ap.parse_args()
    if args.one:
        print(measure(args.one[0], int(args.one[1]), args.steps, args.case), flush=True)
        return
    print("| episodes E | heap | minor page faults / step | system ms / step | user ms / step | wall ms / step |")
    print("|---|---|---|---|---|---|")
    for n in (int(x) for x in args.sizes.split(",")):
        for mode in ("default", "kept"):
            out = subprocess.run([sys.executable, __file__, "--one", mode, str(n), "--steps", str(args.steps),
                                  "--case", args.case], capture_output=True, text=True, check=True).stdout
            print(out.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
