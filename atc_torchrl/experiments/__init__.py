"""The paper's experiments, one command each (`python -m atc_torchrl experiments NAME`; docs/experiments.md).

budgets.py (budgets as data, the command's Options), jobs.py (training jobs in stable, resumable folders),
evals.py (evaluations through the evaluation CLI, kept per label), pool.py (in-process or worker processes),
one module per experiment (performance, convergence, scaling, actions, transfer, referee), report.py (CSV,
Markdown with the paper's figures beside ours, PNG), registry.py (every experiment by name), runner.py, ship.py (weights-only policy files); the command:
commands/experiments.py.
"""
