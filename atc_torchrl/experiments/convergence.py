"""Convergence: episodes to convergence (the paper's rule: the first episode at which the last `window`
training scores are all optimal) per variant and case, against the paper's; the learning curves of every
variant per case on one figure."""

from __future__ import annotations

import statistics

from atc_torchrl.experiments.budgets import PAPER_NAME, Options
from atc_torchrl.experiments.jobs import (Job, converged_text, grid, job_result, job_status, status_text, training_job,
                                          training_scores)
from atc_torchrl.experiments.report import curves_png, folder, md_table, paper, write_outputs

NAME = "convergence"
TITLE = "Episodes to convergence and learning curves, ours beside the paper's"


def budget_text(opts: Options) -> str:
    b = opts.budget
    return ("training episodes per variant: " + ", ".join(f"{c} {b.episodes[c]:,}" for c in opts.cases)
            + f", stop at convergence ({b.window}-episode rule)")


def jobs(opts: Options) -> list[Job]:
    return grid(opts)


def evals(opts: Options) -> list:
    return []


def paper_text(n) -> str:
    return f"{n:,}" if n else "did not converge in 100,000"


def median_text(opts: Options, variant: str, case: str) -> str:
    """The median episodes to convergence over a variant's finished seeds of a case (a dash below two); a seed
    that ran out of budget counts as more than any that converged (so the median itself may be "not within")."""
    jobs = [training_job(opts, variant, case, seed) for seed in opts.seeds]
    done = [r for state, r in (job_status(opts.out, j) for j in jobs) if state == "done"]
    if len(done) < 2:  # one seed: its own row says it
        return "—"
    mid = statistics.median(r.get("converged_at_episode") or float("inf") for r in done)
    text = f"not within {opts.budget.episodes[case]:,}" if mid == float("inf") else f"{mid:,.0f}"
    return f"{text} ({len(done)} seeds: {', '.join(converged_text(r) for r in done)})"


def report(opts: Options):
    published = paper()["episodes_to_convergence"]
    b, d = opts.budget, folder(opts, NAME)
    rows, table, figures = [], [], []
    for job in grid(opts):
        r = job_result(opts.out, job)
        theirs = published[PAPER_NAME[job.variant]][job.case]
        rows.append({"variant": job.variant, "case": job.case, "seed": job.seed, "psi": opts.psi(job.variant),
                     "budget_episodes": b.episodes[job.case], "episodes": (r or {}).get("episodes"),
                     "converged_at_episode": (r or {}).get("converged_at_episode"),
                     "score_rolling": (r or {}).get("score_rolling"), "wall_s": (r or {}).get("wall_s"),
                     "paper_episodes": theirs})
    for variant in opts.variants:
        theirs = [paper_text(published[PAPER_NAME[variant]][case]) for case in opts.cases]
        shown = 0
        for seed in opts.seeds:
            texts = [status_text(opts, training_job(opts, variant, case, seed)) for case in opts.cases]
            if seed != opts.seeds[0]:
                if all(t == "not started" for t in texts):
                    continue  # an extra seed nobody ran: no row of dashes
                texts = ["—" if t == "not started" else t for t in texts]  # extra seeds are run case by case
            shown += 1
            table.append([f"{PAPER_NAME[variant]} s{seed}", *(c for pair in zip(texts, theirs) for c in pair)])
        if shown > 1:
            medians = [median_text(opts, variant, case) for case in opts.cases]
            table.append([f"{PAPER_NAME[variant]}, median of the seeds", *(c for pair in zip(medians, theirs) for c in pair)])
    for case in opts.cases:
        curves, marks = {}, {}
        for job in grid(opts, cases=[case]):
            label = f"{PAPER_NAME[job.variant]} s{job.seed}"
            curves[label] = training_scores(opts.out, job)
            marks[label] = (job_result(opts.out, job) or {}).get("converged_at_episode")
        png = curves_png(d / f"curves_{case}.png", curves, b.window, b.aircraft,
                         f"case {case}: {b.window}-episode rolling mean of the training score", marks)
        figures += [f"![case {case}]({png.name})", ""]
    header = ["variant"] + [f"{c} {who}" for c in opts.cases for who in ("ours", "paper")]
    notes = [f"- Episodes until the last {b.window} training scores are all {b.aircraft} (the paper's rule); "
             "\"not within N (rolling r)\": the budget N ran out first, r = the final rolling score; \"in "
             "training\": a job not finished yet (its episodes so far). Every variant of a case has the same "
             "budget; training stops at convergence. \"—\" in a later seed's row: that seed not run on that case.",
             f"- The baselines trained with psi = {opts.psi_baselines:g} (the paper: none), D2MAV-A with "
             f"{opts.psi('d2mav_a'):g}. The paper trained every variant for 100,000 episodes.",
             "- Curves: dotted lines mark convergence.", ""]
    commands = [job.command(opts.out) for job in grid(opts)]
    return write_outputs(opts, NAME, TITLE, rows, [*notes, md_table(header, table), "", *figures], commands)
