"""Budgets as data, and what one command asks for (Options).

Every variant of a case gets the same training episode budget. The full budget is at least 3x what our
D2MAV-A needs on this machine (case A: median 1,076 episodes over 3 seeds, so 4,000; B: median 2,212, so
7,000; C: 1,198 in the one-hour seed-0 run, so 4,000; D: the transfer study, 4,000, 4x the paper's 908
from C's weights). A variant that has not converged by then is reported "not within N" with its final
rolling score, as the paper reports 100k. The tiny budget exercises every experiment end to end in seconds
(tests/test_experiments.py): its numbers mean nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from atc_torchrl.models.registry import NETWORKS, PAPER_NAME  # noqa: F401 (PAPER_NAME: the experiments' labels)

VARIANTS = tuple(NETWORKS)  # every registered network (conf/model/<name>.yaml), in the registry's order
CASES = ("A", "B", "C")  # the cases of the performance, convergence, scaling, actions and referee studies


@dataclass(frozen=True)
class Budget:
    name: str
    episodes: dict  # case -> training episodes of every variant (train.episodes; convergence.stop=true)
    eval_episodes: int  # fresh episodes per evaluation, in each mode
    scaling_aircraft: tuple  # aircraft counts of the scaling study
    aircraft: int  # env.aircraft: aircraft per episode in training and the scripted floors
    window: int  # convergence.window: the rolling window of the rule and of the curves
    train: tuple = ()  # extra training overrides (Hydra syntax, conf/)
    eval: tuple = ()  # extra evaluation arguments (python -m atc_torchrl evaluate syntax)
    referee_episodes: int = 200  # BlueSky episodes per case (and mode)
    referee_mode: str = "both"
    referee: tuple = ()  # extra arguments of the BlueSky evaluations

    def describe(self) -> str:
        per_case = ", ".join(f"{c} {n:,}" for c, n in self.episodes.items())
        return (f"budget {self.name}: training episodes per variant {per_case} (stop at convergence, "
                f"{self.window}-episode rule), {self.aircraft} aircraft; {self.eval_episodes} fresh evaluation "
                f"episodes per mode; scaling {list(self.scaling_aircraft)} aircraft")


BUDGETS = {
    "full": Budget(
        name="full",
        episodes={"A": 4000, "B": 7000, "C": 4000, "D": 4000},
        eval_episodes=200,
        scaling_aircraft=(10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 150, 200),
        aircraft=30,
        window=150,
    ),
    "tiny": Budget(
        name="tiny",
        episodes={"A": 2, "B": 2, "C": 2, "D": 2},
        eval_episodes=2,
        scaling_aircraft=(4, 8),
        aircraft=4,
        window=3,
        # short batches of 2 episode streams, eager env (no compile), no selection episodes for best.pt
        train=("collector.steps=64", "collector.parallel_episodes=2", "env.compile=false",
               "checkpoint.select_episodes=0", "checkpoint.every=2"),
        eval=("env.compile=false",),
        # one sampled episode per case, BlueSky at the authors' 12 s step (4.5x faster than the 1 s default)
        referee_episodes=1,
        referee_mode="sampled",
        referee=("env.bluesky.dt_s=12",),
    ),
}

# quick: the benchmark's first look (experiments/benchmark.py, 50 fresh episodes a cell); the paper's
# experiments have tiny and full only (the command refuses --budget quick for them: QUICK_ONLY)
BUDGETS["quick"] = replace(BUDGETS["full"], name="quick", eval_episodes=50, referee_episodes=20)
QUICK_ONLY = ("benchmark", "list")


@dataclass(frozen=True)
class Options:
    """What one command asks for (python -m atc_torchrl experiments NAME ...)."""

    budget: Budget
    out: Path
    jobs: int = 2  # processes at once (training runs, evaluations)
    threads: int = 1  # torch threads of each training job: the usable cores shared among the jobs (job_threads)
    cases: tuple = CASES
    variants: tuple = VARIANTS
    seeds: tuple = (0,)
    psi_baselines: float = 0.0  # the speed-change penalty of every variant but D2MAV-A (the paper's: none)
    mvp: bool = False  # also fly BlueSky's MVP (speed only) for the performance table
    train: bool = True  # False (--no-train): evaluate and report the jobs that are done, train nothing
    run: bool = True  # False (--report-only): write the reports from what is done, train and evaluate nothing
    argv: tuple = field(default=(), compare=False)  # the command line, as given (for the reports)
    methods: tuple = ()  # benchmark: play only these methods (empty: all); the report still reads every one done

    def psi(self, variant: str) -> float:
        """The speed-change penalty a variant trains with: D2MAV-A the env default (the paper's 0.001)."""
        from atc_torchrl.envs.config import RewardConfig

        return RewardConfig().psi if variant == "d2mav_a" else self.psi_baselines

    def command(self, name: str) -> str:
        return "python -m atc_torchrl experiments " + " ".join([name, *self.argv])
