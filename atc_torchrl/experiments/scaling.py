"""Scaling: each case's D2MAV-A, unchanged, on other aircraft counts: normalised score (score / aircraft)
and LOS per 100 aircraft, both modes; one figure (a panel for each, a line per case and mode)."""

from __future__ import annotations

from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.evals import checkpoint_eval, eval_result
from atc_torchrl.experiments.jobs import Job, grid
from atc_torchrl.experiments.report import folder, lines_png, md_table, write_outputs

NAME = "scaling"
TITLE = "Scaling: the same D2MAV-A on other aircraft counts"
MODES = ("greedy", "sampled")


def budget_text(opts: Options) -> str:
    b = opts.budget
    return f"aircraft {list(b.scaling_aircraft)}, {b.eval_episodes} episodes each, both modes"


def jobs(opts: Options) -> list[Job]:
    return grid(opts, variants=["d2mav_a"])


def _eval(opts: Options, job: Job, n: int):
    if n == opts.budget.aircraft:  # the trained count: the performance table's evaluation
        return checkpoint_eval(opts, job)
    return checkpoint_eval(opts, job, extra=(f"aircraft={n}",), tag=f"n{n}")


def evals(opts: Options) -> list:
    return [_eval(opts, job, n) for job in jobs(opts) for n in opts.budget.scaling_aircraft]


def report(opts: Options):
    b, d = opts.budget, folder(opts, NAME)
    rows, table, series, los_series, commands = [], [], {}, {}, []
    for job in jobs(opts):
        for mode in MODES:
            series[f"case {job.case} s{job.seed} {mode}"] = ([], [])
            los_series[f"case {job.case} s{job.seed} {mode}"] = ([], [])
        for n in b.scaling_aircraft:
            ev = _eval(opts, job, n)
            commands.append(ev.command())
            r = eval_result(opts.out, ev)
            cells = []
            for mode in MODES:
                s = r[mode] if r else None
                norm = s["score_mean"] / n if s else None
                los = 100 * s["los_aircraft_per_episode"] / n if s else None
                rows.append({"case": job.case, "seed": job.seed, "aircraft": n, "mode": mode,
                             "episodes": s["episodes"] if s else None, "score_mean": s["score_mean"] if s else None,
                             "normalised_score": norm, "los_per_100_aircraft": los})
                cells += [f"{norm:.4f}" if s else None, f"{los:.2f}" if s else None]
                if s:
                    for store, value in ((series, norm), (los_series, los)):
                        xs, ys = store[f"case {job.case} s{job.seed} {mode}"]
                        xs.append(n)
                        ys.append(value)
            table.append([job.case, job.seed, n, *cells, "≈ 1.0" if 10 <= n <= 100 else "—"])
    trained = f"D2MAV-A trained on {b.aircraft} aircraft, unchanged"
    png = lines_png(d / "scaling.png", [
        {"series": series, "xlabel": "aircraft per episode", "ylabel": "normalised score (score / aircraft)",
         "ylim": (0, 1.05)},
        {"series": los_series, "xlabel": "aircraft per episode", "ylabel": "aircraft lost to LOS per 100 aircraft"},
    ], trained)
    header = ["case", "seed", "aircraft", "greedy score / aircraft", "greedy LOS / 100 aircraft",
              "sampled score / aircraft", "sampled LOS / 100 aircraft", "paper"]
    notes = [f"- Each case's D2MAV-A (final weights, trained on {b.aircraft} aircraft) unchanged, {b.eval_episodes} "
             "fresh episodes per count and mode, the project's LOS convention. LOS / 100 aircraft: aircraft lost "
             "to a loss of separation per 100 aircraft flown.",
             "- paper: its Figure \"Normalized performance\" shows D2MAV-A flat at about 1.0 from 10 to 100 "
             "aircraft (no table); 150 and 200 are beyond it.", ""]
    return write_outputs(opts, NAME, TITLE, rows, [*notes, md_table(header, table), "", f"![scaling]({png.name})"],
                         commands)
