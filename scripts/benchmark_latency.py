"""Advisory latency: the time to produce one set of advisories for a sector holding N aircraft.

    python scripts/benchmark_latency.py [--aircraft 100] [--case A] [--reps 200] [--checkpoint PATH] [--bf16]
                                        [--onnx] [--profile]

One advisory set = the observation of the live traffic (intruder selection and features for every aircraft,
`ATCEnv.observe`) + a greedy forward of the policy network (D2MAV-A at the paper's widths, or a checkpoint's).
Runs on one thread (one core), with the sector filled by dense arrivals and held until N aircraft fly at
once. Rows, timed interleaved in one run (rounds of 10 calls each, so a shared machine's load falls on all alike):

- eager:    eager observation + LogitsPolicy (the evaluation policy: TensorDict in and out, eager network);
- compiled: compiled observation + LogitsPolicy;
- fast:     compiled observation + models.inference.Advisor (compiled static-shape greedy graph, fp32);
- fast_bf16 (--bf16): the same under bf16 autocast, with its greedy agreement with fp32;
- onnx (--onnx): compiled observation + the network exported to ONNX (atc_torchrl/interop/onnx_export.py,
  written to <out>/policy.onnx) run by onnxruntime on one thread (OnnxPolicy), the active rows as numpy.

Before timing, the fast (and onnx) path's actions are checked against LogitsPolicy's on --check-steps further
held steps (each a real observation of ~N aircraft): they must be equal. Reports medians and 90th percentiles
of wall time and the median CPU time of this thread (what the call costs a dedicated core), the CPU (lscpu's
model name) and the load average (uptime's) before and after. Prints a table on stderr and the JSON line on stdout
(also <out>/result.json, default runs/benchmark_latency/). --profile adds torch.profiler's table of the fast path.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing too

from benchmark_env import cpu_model  # noqa: E402  (scripts/ is this script's directory)

from atc_torchrl import make_env  # noqa: E402
from atc_torchrl.evaluation.rollout import ConstantPolicy, LogitsPolicy  # noqa: E402
from atc_torchrl.models import make_net  # noqa: E402
from atc_torchrl.models.inference import Advisor  # noqa: E402
from atc_torchrl.utils.hardware import native_bf16  # noqa: E402
from atc_torchrl.utils.report import emit_result, setup_logging  # noqa: E402

OBS_KEYS = ("observation", "intruders", "intruder_mask", "mask")


class OnnxAdvisor:
    """OnnxPolicy with the Advisor's call: the env's [1, M, ...] tensors in, actions [1, M] out (0 on empty slots)."""

    def __init__(self, net, path):
        from atc_torchrl.interop.onnx_export import export_onnx
        from atc_torchrl.interop.onnx_policy import OnnxPolicy

        self.policy = OnnxPolicy(export_onnx(net, path), threads=1)

    def __call__(self, observation, intruders, intruder_mask, mask):
        action = self.policy(*(x[mask].numpy() for x in (observation, intruders, intruder_mask)))
        return torch.zeros(mask.shape, dtype=torch.long).masked_scatter_(mask, torch.from_numpy(action))


def filled_sector(case: str, aircraft: int, compile: bool, trained: dict | None = None):
    """An env (E = 1) whose sector holds all `aircraft` at once: arrivals every step or two, flown on hold.
    trained: the checkpoint's env config, whose observation settings (feature set, advisory levers) it takes."""
    keys = ("features", "advisory", "advisory_min_interval_s", "advisory_step_kt", "reward")
    env = make_env(case, num_envs=1, aircraft=aircraft, seed=0, arrival_min_s=12.0, arrival_max_s=24.0,
                   on_los="continue", compile=compile, **{k: v for k, v in (trained or {}).items() if k in keys})
    td, hold = env.reset(), ConstantPolicy(1)
    while int(td["agents", "mask"].sum()) < aircraft and not bool(td["done"]):
        td = env.step(hold(td))["next"]
    return env, int(td["agents", "mask"].sum())


def held_observations(env, steps: int) -> list:
    """The observations of `steps` further steps on hold (real traffic of about the same size); env advances."""
    td, hold, out = env.observe(), ConstantPolicy(1), []
    for _ in range(steps):
        td = env.step(hold(td))["next"]
        out.append(td.clone())
    return out


def interleaved(fns: dict, reps: int, block: int = 10) -> dict:
    """Each fn `reps` times, in rounds of `block` calls per fn -> median / p90 wall and median thread-CPU ms."""
    for f in fns.values():
        for _ in range(5):  # warm-up (and compile)
            f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(-(-reps // block)):
        for k, f in fns.items():
            for _ in range(block):
                t0, c0 = time.perf_counter(), time.thread_time()
                f()
                cpu[k].append(time.thread_time() - c0)
                wall[k].append(time.perf_counter() - t0)
    out = {}
    for k in fns:
        ts = sorted(wall[k])
        out[k] = {"median_ms": round(1000 * statistics.median(ts), 3), "p90_ms": round(1000 * ts[int(0.9 * len(ts))], 3),
                  "cpu_median_ms": round(1000 * statistics.median(cpu[k]), 3)}
    return out


def agreement(advisor, policy, observations) -> dict:
    """Rows (active aircraft) where `advisor` gives LogitsPolicy's greedy action, over real observations."""
    same = rows = 0
    for td in observations:
        mask = td["agents", "mask"]
        ref = policy(td.clone())["agents", "action"]
        got = advisor(*(td["agents", k] for k in OBS_KEYS))
        same += int((got == ref)[mask].sum())
        rows += int(mask.sum())
    return {"rows": rows, "agree": same, "fraction": round(same / max(rows, 1), 6)}


def profile_table(fn, reps: int = 100) -> str:
    from torch.profiler import profile

    with profile() as p:
        for _ in range(reps):
            fn()
    return p.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)


@torch.no_grad()
def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--aircraft", type=int, default=100)
    p.add_argument("--case", default="A")
    p.add_argument("--reps", type=int, default=200)
    p.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: D2MAV-A, paper widths)")
    p.add_argument("--bf16", action="store_true", help="also time the fast path under bf16 autocast")
    p.add_argument("--onnx", action="store_true", help="also time the network exported to ONNX (onnxruntime)")
    p.add_argument("--check-steps", type=int, default=40, help="held steps whose actions the fast path must match")
    p.add_argument("--profile", action="store_true", help="print torch.profiler's table of the fast path")
    p.add_argument("--out", default="runs/benchmark_latency")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(1)
    load_before = [round(x, 2) for x in os.getloadavg()]
    cpu = cpu_model()
    log.info("%s (native bf16: %s), 1 thread; load average %s", cpu, native_bf16(), load_before)
    if a.checkpoint:
        from dataclasses import asdict

        from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint

        net, train_cfg = network_from_checkpoint(load_checkpoint(a.checkpoint), a.checkpoint)
        trained = asdict(train_cfg.env)
    else:
        trained = None
        torch.manual_seed(0)  # the same untrained weights every run (bf16's agreement depends on them)
        net = make_net("d2mav_a").eval()
    policy = LogitsPolicy(net, greedy=True)
    advisors = {"fast": Advisor(net)}
    if a.bf16:
        advisors["fast_bf16"] = Advisor(net, bf16=True)
    if a.onnx:
        advisors["onnx"] = OnnxAdvisor(net, Path(a.out) / "policy.onnx")

    eager_env, active = filled_sector(a.case, a.aircraft, compile=False, trained=trained)
    env, _ = filled_sector(a.case, a.aircraft, compile=True, trained=trained)
    obs = env.observe()
    k_real = int(obs["agents", "intruder_mask"].sum(-1).max())
    tensors = tuple(obs["agents", k] for k in OBS_KEYS)

    def advise(adv, e):
        def run():
            td = e.observe().get("agents")
            return adv(*(td.get(k) for k in OBS_KEYS))
        return run

    fns = {"observe eager": eager_env.observe, "observe compiled": env.observe,
           "LogitsPolicy": lambda: policy(obs.clone()),
           "advisories eager": lambda: policy(eager_env.observe()),
           "advisories compiled": lambda: policy(env.observe())}
    for name, adv in advisors.items():
        fns[f"Advisor {name}"] = lambda adv=adv: adv(*tensors)
        fns[f"advisories {name}"] = advise(adv, env)
    t = interleaved(fns, a.reps)
    rows = {"eager": {"observe": t["observe eager"], "policy": t["LogitsPolicy"], "advisories": t["advisories eager"]},
            "compiled": {"observe": t["observe compiled"], "policy": t["LogitsPolicy"],
                         "advisories": t["advisories compiled"]}}
    for name in advisors:
        rows[name] = {"observe": t["observe compiled"], "policy": t[f"Advisor {name}"], "advisories": t[f"advisories {name}"]}
    if a.profile:
        print(profile_table(advise(advisors["fast"], env)), file=sys.stderr)

    # after the timing (the held steps move the traffic on): the fast path's actions on real observations
    checks = held_observations(env, a.check_steps)
    for name, adv in advisors.items():
        rows[name]["agreement_with_logits_policy"] = agreement(adv, policy, checks)
    fast = rows["fast"]["agreement_with_logits_policy"]
    if fast["agree"] != fast["rows"]:
        log.warning("the fast path's actions differ from LogitsPolicy's on %d of %d rows", fast["rows"] - fast["agree"],
                    fast["rows"])
    base = rows["compiled"]["advisories"]["median_ms"]
    log.info("%d aircraft (up to %d intruders each), one thread, median wall (CPU) ms:", active, k_real)
    for name, r in rows.items():
        ag = r.get("agreement_with_logits_policy")
        log.info("  %-9s observe %.3f (%.3f) + policy %.3f (%.3f) -> advisories %.3f (%.3f), p90 %.3f; %.2fx compiled%s",
                 name, r["observe"]["median_ms"], r["observe"]["cpu_median_ms"], r["policy"]["median_ms"],
                 r["policy"]["cpu_median_ms"], r["advisories"]["median_ms"], r["advisories"]["cpu_median_ms"],
                 r["advisories"]["p90_ms"], base / r["advisories"]["median_ms"],
                 f"; actions = LogitsPolicy's on {ag['agree']}/{ag['rows']} rows" if ag else "")
    load_after = [round(x, 2) for x in os.getloadavg()]
    log.info("load average %s -> %s (2 cores); target 1 ms", load_before, load_after)
    result = {"case": a.case, "aircraft": a.aircraft, "active_aircraft": active, "max_real_intruders": k_real,
              "threads": 1, "cpu": cpu, "native_bf16": native_bf16(), "cores": os.cpu_count(),
              "load_before": load_before, "load_after": load_after, "checkpoint": a.checkpoint, **rows,
              "speedup_fast_vs_compiled": round(base / rows["fast"]["advisories"]["median_ms"], 3), "target_ms": 1.0}
    if a.onnx:
        result["speedup_onnx_vs_fast"] = round(rows["fast"]["advisories"]["median_ms"]
                                               / rows["onnx"]["advisories"]["median_ms"], 3)
    emit_result(result, a.out)


if __name__ == "__main__":
    main()
