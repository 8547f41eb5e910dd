"""Paired score differences between evaluations of the same fresh episodes.

Evaluations with the same case, seed and episode count play the same traffic draws (the evaluation seed
stream), so each episode pairs up across policies and the difference of the means has a far smaller
standard error than two independent means. Prints, per mode, the reference minus each other evaluation:
mean +- standard error over the paired episodes, and the aircraft each lost.

    python scripts/paired_scores.py experiments/evals/d2mav_a_B_s0_last_project \
        experiments/evals/d2ma_time_B_s0_last_project experiments/evals/d2ma_time_B_s0_best_project
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path


def episode_scores(folder: Path) -> tuple[dict, dict]:
    """-> ({mode: [score per episode]}, the result.json identity that fixes the episodes)."""
    scores: dict[str, list[int]] = {}
    with open(folder / "episodes.csv", newline="") as f:
        for row in csv.DictReader(f):
            scores.setdefault(row["mode"], []).append(int(row["score"]))
    r = json.loads((folder / "result.json").read_text())
    return scores, {k: r.get(k) for k in ("case", "aircraft", "eval_seed", "simulator")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reference", type=Path)
    ap.add_argument("others", type=Path, nargs="+")
    args = ap.parse_args()
    ref, ref_id = episode_scores(args.reference)
    print(f"| {args.reference.name} minus | mode | paired difference (mean +- SE) | episodes | aircraft lost: "
          "reference / other |")
    print("|---|---|---|---|---|")
    for folder in args.others:
        other, other_id = episode_scores(folder)
        if other_id != ref_id:
            raise SystemExit(f"{folder}: other episodes than {args.reference} ({other_id} against {ref_id}); "
                             "pair evaluations of the same case, aircraft, seed and simulator")
        for mode in sorted(set(ref) & set(other)):
            a, b = ref[mode], other[mode]
            n = min(len(a), len(b))
            d = [x - y for x, y in zip(a[:n], b[:n])]
            mean = sum(d) / n
            se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else float("nan")
            lost = (sum(ref_id["aircraft"] - x for x in a[:n]), sum(ref_id["aircraft"] - x for x in b[:n]))
            print(f"| {folder.name} | {mode} | {mean:+.3f} +- {se:.3f} | {n} | {lost[0]} / {lost[1]} |")


if __name__ == "__main__":
    main()
