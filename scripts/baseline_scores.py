"""Mean scores of the scripted floors (random and always-hold) on each case, beside the paper's random row.

    python scripts/baseline_scores.py --episodes 200
Prints a table on stderr and the JSON line on stdout (also runs/baseline_scores/result.json).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import yaml

from atc_torchrl import make_env
from atc_torchrl.evaluation.rollout import ConstantPolicy, play, summarize
from atc_torchrl.models import RandomPolicy
from atc_torchrl.utils.report import emit_result, setup_logging

PAPER = Path(__file__).resolve().parents[1] / "docs" / "reference" / "paper_results.yaml"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--cases", default="A,B,C,D")
    p.add_argument("--aircraft", type=int, default=30)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--out", default="runs/baseline_scores")
    a = p.parse_args()
    log = setup_logging()
    torch.set_num_threads(2)
    paper = yaml.safe_load(PAPER.read_text())["policy_performance"]["Random"] if PAPER.exists() else {}
    result = {}
    for case in a.cases.split(","):
        row = {}
        for name, policy in (("random", RandomPolicy(seed=a.seed)), ("hold", ConstantPolicy(1))):
            env = make_env(case, num_envs=min(a.num_envs, a.episodes), aircraft=a.aircraft, seed=a.seed)
            row[name] = summarize(play(env, policy, a.episodes, desc=f"{case} {name}"))
        paper_row = paper.get(case)
        log.info(
            "case %s: random %.2f +- %.2f (paper random %s) | hold %.2f +- %.2f | LOS/episode random %.2f hold %.2f",
            case, row["random"]["score_mean"], row["random"]["score_std"],
            f"{paper_row['mean']} +- {paper_row['std']}" if paper_row else "n/a",
            row["hold"]["score_mean"], row["hold"]["score_std"],
            row["random"]["los_aircraft_per_episode"], row["hold"]["los_aircraft_per_episode"],
        )
        result[case] = {"random": row["random"], "hold": row["hold"], "paper_random": paper_row}
    emit_result({"aircraft": a.aircraft, "episodes": a.episodes, "cases": result}, a.out)


if __name__ == "__main__":
    main()
