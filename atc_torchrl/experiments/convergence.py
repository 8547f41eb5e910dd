"""Convergence: episodes to convergence (the paper's rule: the first episode at which the last `window`
training scores are all optimal) per variant and case, against the paper's; the learning curves of every
variant per case on one figure."""

from __future__ import annotations

from atc_torchrl.experiments.budgets import PAPER_NAME, Options
from atc_torchrl.experiments.jobs import Job, grid, job_result, status_text, training_job, training_scores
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
        for seed in opts.seeds:
            cells = []
            for case in opts.cases:
                row = next(r for r in rows if (r["variant"], r["case"], r["seed"]) == (variant, case, seed))
                cells += [status_text(opts, training_job(opts, variant, case, seed)),
                          paper_text(row["paper_episodes"])]
            table.append([f"{PAPER_NAME[variant]} s{seed}", *cells])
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
             "budget; training stops at convergence.",
             f"- The baselines trained with psi = {opts.psi_baselines:g} (the paper: none), D2MAV-A with "
             f"{opts.psi('d2mav_a'):g}. The paper trained every variant for 100,000 episodes.",
             "- Curves: dotted lines mark convergence.", ""]
    commands = [job.command(opts.out) for job in grid(opts)]
    return write_outputs(opts, NAME, TITLE, rows, [*notes, md_table(header, table), "", *figures], commands)
