"""Advisory latency: the time to produce one set of advisories for a sector holding N aircraft.

    python scripts/benchmark_latency.py [--aircraft 100] [--case A] [--reps 200] [--checkpoint PATH]

One advisory set = the observation of the live traffic (intruder selection and features for every aircraft,
`ATCEnv.observe`) + a greedy forward of the policy network (D2MAV-A at the paper's widths, or a checkpoint's).
Runs on one thread (one core), with the sector filled by dense arrivals and held until N aircraft fly at
once. Reports the median and 90th percentile over `--reps` repetitions, eager and with torch.compile for
the observation (the network runs eagerly). Prints a table on stderr and the JSON line on stdout (also
<out>/result.json, default runs/benchmark_latency/).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing too

from atc_torchrl import make_env  # noqa: E402
from atc_torchrl.evaluation.rollout import ConstantPolicy, LogitsPolicy  # noqa: E402
from atc_torchrl.models import make_net  # noqa: E402
from atc_torchrl.utils.report import emit_result, setup_logging  # noqa: E402


def filled_sector(case: str, aircraft: int, compile: bool):
    """An env (E = 1) whose sector holds all `aircraft` at once: arrivals every step or two, flown on hold."""
    env = make_env(case, num_envs=1, aircraft=aircraft, seed=0, arrival_min_s=12.0, arrival_max_s=24.0,
                   on_los="continue", compile=compile)
    td, hold = env.reset(), ConstantPolicy(1)
    while int(td["agents", "mask"].sum()) < aircraft and not bool(td["done"]):
        td = env.step(hold(td))["next"]
    return env, int(td["agents", "mask"].sum())


def timed(fn, reps: int) -> dict:
    for _ in range(5):  # warm-up (and compile)
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return {"median_ms": round(1000 * statistics.median(ts), 3), "p90_ms": round(1000 * ts[int(0.9 * len(ts))], 3)}


@torch.no_grad()
def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--aircraft", type=int, default=100)
    p.add_argument("--case", default="A")
    p.add_argument("--reps", type=int, default=200)
    p.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: D2MAV-A, paper widths)")
    p.add_argument("--out", default="runs/benchmark_latency")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(1)
    if a.checkpoint:
        from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint

        net = network_from_checkpoint(load_checkpoint(a.checkpoint), a.checkpoint)[0]
    else:
        net = make_net("d2mav_a").eval()
    policy = LogitsPolicy(net, greedy=True)
    rows = {}
    for compile in (False, True):
        env, active = filled_sector(a.case, a.aircraft, compile)
        obs = env.observe()
        k_real = int(obs["agents", "intruder_mask"].sum(-1).max())
        rows["compiled" if compile else "eager"] = {
            "active_aircraft": active,
            "max_real_intruders": k_real,
            "observe": timed(env.observe, a.reps),
            "policy": timed(lambda: policy(obs.clone()), a.reps),
            "advisories": timed(lambda: policy(env.observe()), a.reps),
        }
        r = rows["compiled" if compile else "eager"]
        log.info("%s: %d aircraft (up to %d intruders each): observe %.3f ms + policy %.3f ms -> advisories "
                 "%.3f ms (median; p90 %.3f)", "compiled" if compile else "eager", active, k_real,
                 r["observe"]["median_ms"], r["policy"]["median_ms"], r["advisories"]["median_ms"],
                 r["advisories"]["p90_ms"])
    result = {"case": a.case, "aircraft": a.aircraft, "threads": 1, "checkpoint": a.checkpoint, **rows,
              "target_ms": 1.0}
    emit_result(result, a.out)


if __name__ == "__main__":
    main()
