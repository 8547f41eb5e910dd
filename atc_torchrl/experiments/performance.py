"""Policy performance: every variant x case, the final weights on fresh episodes, greedy and sampled, with
the scripted policies beside them, in both LOS conventions, and the paper's Table beside ours."""

from __future__ import annotations

import logging

from atc_torchrl.experiments.budgets import PAPER_NAME, Options
from atc_torchrl.experiments.evals import (
    BLUESKY_WORKERS, CONVENTIONS, best_differs, bluesky_installed, checkpoint_eval, eval_result, scripted_eval,
    scripted_policies,
)
from atc_torchrl.experiments.jobs import Job, grid, labelled
from atc_torchrl.experiments.report import DASH, md_table, paper, score, write_outputs
from atc_torchrl.models.registry import SCRIPTED

log = logging.getLogger("atc_torchrl")

NAME = "performance"
TITLE = "Policy performance: score on fresh episodes, ours beside the paper's"
CONVENTION_TEXT = {"project": "project LOS (continuous, every pair; intruders: paper's rule + 10 nm)",
                   "paper": "authors' LOS (nearest selected intruder at the instants; paper's rule alone)"}


def budget_text(opts: Options) -> str:
    b = opts.budget
    return (f"{b.eval_episodes} fresh episodes per mode and LOS convention; training: "
            + ", ".join(f"{c} {b.episodes[c]:,}" for c in opts.cases) + " episodes per variant")


def jobs(opts: Options) -> list[Job]:
    return grid(opts)


def _needs_bluesky(policy: str) -> bool:
    return SCRIPTED[policy].simulator == "bluesky"


def _bluesky_extra(opts: Options) -> tuple:
    return ("simulator=bluesky", *BLUESKY_WORKERS, *opts.budget.referee)


def _scripted(opts: Options) -> list[str]:
    names = scripted_policies(bluesky=opts.mvp)
    if not bluesky_installed():
        for name in [n for n in names if _needs_bluesky(n)]:
            log.info(f"performance: {name} skipped: BlueSky is not installed (pip install -e \".[bluesky]\")")
            names.remove(name)
    return names


def rows_of(opts: Options):
    """(case, label, job or None, weights, policy, {setting: Eval}) per table row."""
    out = []
    for case in opts.cases:
        for job in grid(opts, cases=[case]):
            for weights in ("last", "best"):
                if weights == "best" and not best_differs(opts.out, job):
                    continue
                label = PAPER_NAME[job.variant] + f" s{job.seed}" + (" (best.pt)" if weights == "best" else "")
                out.append((case, label, job, weights, job.variant,
                            {s: checkpoint_eval(opts, job, weights, s) for s in CONVENTIONS}))
        for policy in _scripted(opts):
            extra = _bluesky_extra(opts) if _needs_bluesky(policy) else ()
            out.append((case, policy, None, None, policy,
                        {s: scripted_eval(opts, policy, case, s, extra) for s in CONVENTIONS}))
    return out


def evals(opts: Options) -> list:
    return [ev for row in rows_of(opts) for ev in row[5].values()]


def report(opts: Options):
    published = paper()["policy_performance"]
    rows, sections, commands = [], [], []
    header = ["policy", "psi"] + [f"{m} ({s} LOS)" for s in CONVENTIONS for m in ("greedy", "sampled")] + ["paper"]
    tables = {case: [] for case in opts.cases}
    for case, label, job, weights, policy, evs in rows_of(opts):
        theirs = (published.get(PAPER_NAME.get(policy, ""), {}) or {}).get(case)
        psi = f"{opts.psi(policy):g}" if job else DASH
        shown = labelled(opts, job, label)
        cells = []
        for setting, ev in evs.items():
            r = eval_result(opts.out, ev)
            commands.append(ev.command())
            modes = r["modes"] if r else (["scripted"] if job is None else ["greedy", "sampled"])
            for m in ("greedy", "sampled"):
                s = r.get("scripted" if job is None else m) if r else None
                cells.append(score(s) if (job is not None or m == "greedy") else "")
            for m in modes:
                s = r[m] if r else {}
                rows.append({"case": case, "policy": label, "variant": policy, "seed": job.seed if job else "",
                             "weights": f"{weights}.pt" if job else "", "psi": psi, "convention": setting,
                             "mode": m, "episodes": s.get("episodes"), "score_mean": s.get("score_mean"),
                             "score_std": s.get("score_std"), "score_median": s.get("score_median"),
                             "los_aircraft_per_episode": s.get("los_aircraft_per_episode"),
                             "los_pairs_per_episode": s.get("los_pairs_per_episode"),
                             "paper_mean": (theirs or {}).get("mean"), "paper_std": (theirs or {}).get("std"),
                             "paper_median": (theirs or {}).get("median")})
        tables[case].append([shown, psi, *cells, score(theirs)])
    for case, table in tables.items():
        sections += [f"## Case {case}", "", md_table(header, table), ""]
    b = opts.budget
    notes = [
        "Cells: mean ± std (median) of the score (aircraft reaching their goal with no LOS, of "
        f"{b.aircraft}) over {b.eval_episodes} fresh episodes (the evaluation seed stream, which training never "
        "plays); greedy = argmax of the policy's logits, sampled = actions drawn from them, on the same episodes. "
        "Scripted policies have one mode, shown in the greedy column.",
        "Rows: each job's final weights (weights/last.pt); a \"(best.pt)\" row where the run's recommended "
        "checkpoint holds other weights.",
        f"psi: the speed-change penalty trained with. The baselines are trained as the paper trained them, with "
        f"psi = {opts.psi_baselines:g} (the paper: none; `--psi-baselines` changes it); D2MAV-A with "
        f"psi = {opts.psi('d2mav_a'):g}.",
        *[f"{s} LOS: {CONVENTION_TEXT[s]}." for s in CONVENTIONS],
        "paper: the paper's Table (200 episodes, in BlueSky, the authors' convention); no figure for the scripted "
        "policies other than Random.",
    ]
    return write_outputs(opts, NAME, TITLE, rows, ["- " + n for n in notes] + [""] + sections, commands)
