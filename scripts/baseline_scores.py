"""Mean scores of the scripted policies of atc_torchrl/models/registry.py that fly the fast simulator
(random, always-hold, the rule-based scheduler of models/rules.py, ...) on each case, beside the paper's
random row.

    python scripts/baseline_scores.py --episodes 200
    python scripts/baseline_scores.py --episodes 200 --policies rules     # one of them
Prints a table on stderr and the JSON line on stdout (also runs/baseline_scores/result.json).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import yaml

from atc_torchrl import make_env
from atc_torchrl.evaluation.rollout import play, summarize
from atc_torchrl.models.registry import SCRIPTED
from atc_torchrl.utils.report import emit_result, setup_logging

POLICIES = tuple(name for name, p in SCRIPTED.items() if p.simulator is None)  # mvp needs BlueSky
PAPER = Path(__file__).resolve().parents[1] / "docs" / "reference" / "paper_results.yaml"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--cases", default="A,B,C,D")
    p.add_argument("--policies", default=",".join(POLICIES), help="a comma-separated subset of " + ",".join(POLICIES))
    p.add_argument("--aircraft", type=int, default=30)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--out", default="runs/baseline_scores")
    a = p.parse_args()
    names = a.policies.split(",")
    if set(names) - set(POLICIES):
        p.error(f"--policies {a.policies}: choose from {','.join(POLICIES)}")
    log = setup_logging()
    torch.set_num_threads(2)
    paper = yaml.safe_load(PAPER.read_text())["policy_performance"]["Random"] if PAPER.exists() else {}
    result = {}
    for case in a.cases.split(","):
        row = {}
        policies = {name: SCRIPTED[name].build(a.seed) for name in names}  # random: its actions from a.seed
        for name in names:
            env = make_env(case, num_envs=min(a.num_envs, a.episodes), aircraft=a.aircraft, seed=a.seed)
            row[name] = summarize(play(env, policies[name], a.episodes, desc=f"{case} {name}"))
        paper_row = paper.get(case)
        log.info("case %s: %s | paper random %s", case, " | ".join(
            f"{n} {r['score_mean']:.2f} +- {r['score_std']:.2f} (LOS/episode {r['los_aircraft_per_episode']:.2f})"
            for n, r in row.items()), f"{paper_row['mean']} +- {paper_row['std']}" if paper_row else "n/a")
        result[case] = {**row, "paper_random": paper_row}
    emit_result({"aircraft": a.aircraft, "episodes": a.episodes, "cases": result}, a.out)


if __name__ == "__main__":
    main()
