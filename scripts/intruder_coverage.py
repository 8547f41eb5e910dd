"""How much of what D2MAV-A attends to would the N-closest baselines (D2MA, D2MA-Time) see?

Plays a trained D2MAV-A policy on fresh episodes (the evaluation seed stream, greedy) and, at every active
agent-step, compares its attention weights with the N intruders that D2MA (sorted by distance) and D2MA-Time
(sorted by time to the crossing) would keep. Prints per checkpoint: the intruder count distribution, the
share of agent-steps with more than N intruders, and the attention mass on each baseline's N picks (1.0 = the
baseline sees everything the attention uses).

    python scripts/intruder_coverage.py experiments/runs/d2mav_a_{A,B,C}_s0/weights/last.pt --episodes 50
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict

import torch

from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.evaluation.evaluate import evaluate_policy, mode_policy
from atc_torchrl.models.baselines import relevance_key, sort_intruders


class Coverage:
    """Accumulates, over the rows the network sees, the attention mass on each sort's first n intruders."""

    def __init__(self, n: int, k_max: int = 64):
        self.n = n
        self.hist = torch.zeros(k_max + 1, dtype=torch.long)
        self.sums = {f"{sort}_{who}": 0.0 for sort in ("distance", "time") for who in ("all", "over_n")}
        self.argmax_in = {f"{sort}_over_n": 0 for sort in ("distance", "time")}
        self.rows = {"all": 0, "over_n": 0}
        self.top_weight = 0.0  # the largest weight of each row (1 = all attention on one intruder)
        self.nearest_weight = 0.0  # the weight of the nearest intruder

    @torch.no_grad()
    def record(self, eta, own, intruders, mask):
        """eta [N, K]: the attention weights the network used on these rows."""
        counts = mask.sum(-1)
        self.hist += torch.bincount(counts.clamp_max(len(self.hist) - 1), minlength=len(self.hist))
        some, over = counts > 0, counts > self.n
        self.rows["all"] += int(some.sum())
        self.rows["over_n"] += int(over.sum())
        if not some.any():
            return
        top = eta.argmax(-1, keepdim=True)
        self.top_weight += float(eta.max(-1).values[some].sum())
        for sort in ("distance", "time"):
            order = sort_intruders(relevance_key(own, intruders, sort), mask)
            if sort == "distance":  # the nearest intruder: the first of the distance order
                self.nearest_weight += float(eta.gather(1, order[:, :1])[some].sum())
            picks = order[:, : self.n]
            mass = eta.gather(1, picks).sum(-1)  # padding has zero weight, so picks beyond the count add 0
            self.sums[f"{sort}_all"] += float(mass[some].sum())
            self.sums[f"{sort}_over_n"] += float(mass[over].sum())
            self.argmax_in[f"{sort}_over_n"] += int((picks == top).any(-1)[over].sum())

    def report(self) -> dict:
        counts = torch.arange(len(self.hist), dtype=torch.float64)
        total = max(int(self.hist.sum()), 1)
        some = max(self.rows["all"], 1)
        over = max(self.rows["over_n"], 1)
        out = {
            "agent_steps": int(self.hist.sum()),
            "intruders_mean": float((self.hist * counts).sum() / total),
            "intruders_p95": int(torch.searchsorted(self.hist.cumsum(0).double() / total, 0.95)),
            "share_over_n": self.rows["over_n"] / total,
            "top_weight": self.top_weight / some,
            "nearest_weight": self.nearest_weight / some,
        }
        for sort in ("distance", "time"):
            out[f"mass_{sort}_all"] = self.sums[f"{sort}_all"] / some
            out[f"mass_{sort}_over_n"] = self.sums[f"{sort}_over_n"] / over
            out[f"argmax_in_{sort}_over_n"] = self.argmax_in[f"{sort}_over_n"] / over
        return out


def measure(path: str, episodes: int, n: int, num_envs: int) -> dict:
    payload = load_checkpoint(path)
    net, cfg = network_from_checkpoint(payload, path)
    if not hasattr(net, "attention"):
        raise SystemExit(f"{path}: model {cfg.model.name} has no attention; give a D2MAV-A checkpoint")
    cov = Coverage(n)
    summarize, attention, used = net.summarize, net.attention, {}

    def attending(s, intruders, mask):  # keeps the weights the summary is made of: attention computed once
        used["eta"], c = attention(s, intruders, mask)
        return used["eta"], c

    def recording(s, own, intruders, mask):  # the network's own summary, its weights recorded on the way
        out = summarize(s, own, intruders, mask)
        cov.record(used.pop("eta"), own, intruders, mask)
        return out

    net.summarize, net.attention = recording, attending
    env_cfg = {**asdict(cfg.env), "compile": False}
    summary, _ = evaluate_policy(mode_policy(net, "greedy", cfg.seed), env_cfg, episodes, num_envs, cfg.seed,
                                 progress=True, desc=f"{cfg.env.case} greedy")
    return {"case": cfg.env.case, "score_mean": summary["score_mean"], **cov.report()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--n", type=int, default=5, help="the baselines' N (the paper: 5)")
    ap.add_argument("--num-envs", type=int, default=25)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for path in args.checkpoints:
        t0 = time.perf_counter()
        rows.append(measure(path, args.episodes, args.n, args.num_envs))
        print(f"{path}: {time.perf_counter() - t0:.0f} s", flush=True)
    n = args.n
    print(f"\nD2MAV-A greedy, {args.episodes} fresh episodes per case; N = {n}")
    print(f"| case | score | intruders per agent-step (mean / p95) | agent-steps with > {n} | attention mass on "
          f"D2MA's {n} (all / >{n}) | on D2MA-Time's {n} (all / >{n}) | top-weighted intruder among D2MA's / "
          f"D2MA-Time's {n} (>{n}) | largest weight | nearest's weight |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['score_mean']:.2f} | {r['intruders_mean']:.1f} / {r['intruders_p95']} | "
              f"{100 * r['share_over_n']:.0f} % | {r['mass_distance_all']:.4f} / {r['mass_distance_over_n']:.4f} | "
              f"{r['mass_time_all']:.4f} / {r['mass_time_over_n']:.4f} | "
              f"{100 * r['argmax_in_distance_over_n']:.0f} % / {100 * r['argmax_in_time_over_n']:.0f} % | "
              f"{r['top_weight']:.3f} | {r['nearest_weight']:.3f} |")


if __name__ == "__main__":
    main()
