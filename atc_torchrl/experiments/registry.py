"""Every experiment by name: the module that defines it (NAME, TITLE, jobs, evals, report, budget_text;
docs/experiments.md). `python -m atc_torchrl experiments NAME` and the runner read this table; `all` runs
them in its order (every training job once, before any evaluation). A new experiment is its module and one
entry here."""

from __future__ import annotations

import importlib

EXPERIMENTS = {
    "performance": "atc_torchrl.experiments.performance",
    "convergence": "atc_torchrl.experiments.convergence",
    "scaling": "atc_torchrl.experiments.scaling",
    "actions": "atc_torchrl.experiments.actions",
    "transfer": "atc_torchrl.experiments.transfer",
    "referee": "atc_torchrl.experiments.referee",
    "benchmark": "atc_torchrl.experiments.benchmark",
}
# `all`: the paper's study, in this order (the benchmark, beyond the paper and hours long, runs on its own)
ALL = tuple(name for name in EXPERIMENTS if name != "benchmark")
COMMANDS = ("all", "list", "ship")  # the command's other names: every experiment, their progress, a policy file


def load(name: str):
    """The module of experiment `name`."""
    return importlib.import_module(EXPERIMENTS[name])
