"""Transfer: case D (every episode one of A, B, C) trained from case C's D2MAV-A weights against from
scratch: episodes to convergence (the paper: 908 against 37,172) and both learning curves."""

from __future__ import annotations

from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.jobs import Job, job_result, status_text, training_job, training_scores
from atc_torchrl.experiments.report import curves_png, folder, md_table, paper, write_outputs

NAME = "transfer"
# Fine-tuning at a lower learning rate than training from scratch (1e-3; the paper: 1e-4 throughout): at 1e-3
# the fresh optimiser knocks the transferred policy down in its first updates and, while sector A is relearned,
# costs B and C what they had (RESULTS.md, "Transfer"); 3e-4 keeps them.
FINE_TUNE_LR = "3e-4"  # as written in the override and the job folder
TITLE = "Transfer to case D: from case C's weights against from scratch"


def budget_text(opts: Options) -> str:
    b = opts.budget
    return f"case D: {b.episodes['D']:,} episodes each (case C's job: {b.episodes['C']:,}); --cases does not apply"


def _jobs(opts: Options, seed: int) -> dict[str, Job]:
    source = training_job(opts, "d2mav_a", "C", seed)
    # from C before scratch: the short transfer run reports first, the long scratch run resumes later
    return {"source": source,
            "from C": training_job(opts, "d2mav_a", "D", seed, tag="fromC", init_from=source),
            f"from C, lr {FINE_TUNE_LR}": training_job(opts, "d2mav_a", "D", seed, tag=f"fromC_lr{FINE_TUNE_LR}",
                                                        init_from=source, extra=(f"algo.lr={FINE_TUNE_LR}",)),
            "scratch": training_job(opts, "d2mav_a", "D", seed)}


def jobs(opts: Options) -> list[Job]:
    return [j for s in opts.seeds for j in _jobs(opts, s).values()]


def evals(opts: Options) -> list:
    return []


def report(opts: Options):
    b, d = opts.budget, folder(opts, NAME)
    published = paper()["transfer_case_D"]
    rows, table, figures, commands = [], [], [], []
    for seed in opts.seeds:
        curves, marks = {}, {}
        for key, job in _jobs(opts, seed).items():
            commands.append(job.command(opts.out))
            if key == "source":
                continue
            r = job_result(opts.out, job)
            paper_n = published["scratch" if key == "scratch" else "transfer_from_C"]  # both from-C jobs: 908
            rows.append({"start": key, "seed": seed, "budget_episodes": b.episodes["D"],
                         "episodes": (r or {}).get("episodes"), "converged_at_episode": (r or {}).get("converged_at_episode"),
                         "score_rolling": (r or {}).get("score_rolling"), "wall_s": (r or {}).get("wall_s"),
                         "paper_episodes": paper_n})
            table.append([key, seed, status_text(opts, job), f"{(r or {}).get('wall_s', 0):,.0f} s" if r else None,
                          f"{paper_n:,}"])
            curves[f"{key} s{seed}"] = training_scores(opts.out, job)
            marks[f"{key} s{seed}"] = (r or {}).get("converged_at_episode")
        png = curves_png(d / f"curves_s{seed}.png", curves, b.window, b.aircraft,
                         f"case D, D2MAV-A, seed {seed}: from case C's weights and from scratch", marks)
        figures += [f"![seed {seed}]({png.name})", ""]
    notes = ["- D2MAV-A on case D (each episode flies one of the sectors A, B, C). \"from C\": the network starts "
             "from case C's final weights (init_from=, a fresh optimiser and counters), \"scratch\": from a "
             "random initialisation; the same budget and convergence rule. \"from C, lr "
             f"{FINE_TUNE_LR}\": fine-tuned at that learning rate (the others at the default 1e-3).", ""]
    header = ["start", "seed", "converged at episode (ours)", "training time", "paper"]
    return write_outputs(opts, NAME, TITLE, rows, [*notes, md_table(header, table), "", *figures], commands)
