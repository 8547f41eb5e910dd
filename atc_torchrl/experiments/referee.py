"""BlueSky as referee: each case's final D2MAV-A flown in BlueSky (its own LNAV and performance model):
score and BlueSky's own conflict-detection LOS count beside the fast backend's on the same episodes. With
the scripted `mvp` policy (BlueSky's MVP, speed only; models/registry.py) it is flown there too."""

from __future__ import annotations

import logging

from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.evals import (
    BLUESKY_WORKERS, bluesky_installed, checkpoint_eval, eval_result, scripted_eval, scripted_policies,
)
from atc_torchrl.experiments.jobs import Job, grid
from atc_torchrl.experiments.report import DASH, md_table, paper, score, write_outputs

log = logging.getLogger("atc_torchrl")

NAME = "referee"
TITLE = "BlueSky as referee of the final D2MAV-A policies"


def budget_text(opts: Options) -> str:
    b = opts.budget
    return (f"{b.referee_episodes} BlueSky episodes per case ({b.referee_mode} mode{'s' if b.referee_mode == 'both' else ''}), "
            f"one process each, {opts.jobs} at once")


def jobs(opts: Options) -> list[Job]:
    return grid(opts, variants=["d2mav_a"])


def _extra(opts: Options, simulator: str, scripted: bool = False) -> tuple:
    b = opts.budget
    mode = () if scripted else (f"mode={b.referee_mode}",)
    # one process, one episode at a time on both backends: the same episode stream (paired)
    return (f"simulator={simulator}", *BLUESKY_WORKERS, *mode, *b.referee)


def _evals(opts: Options, job: Job) -> dict:
    b = opts.budget
    out = {sim: checkpoint_eval(opts, job, extra=_extra(opts, sim), tag=f"referee_{sim}", episodes=b.referee_episodes)
           for sim in ("bluesky", "vector")}
    if "mvp" in scripted_policies(bluesky=True):
        out["mvp"] = scripted_eval(opts, "mvp", job.case, extra=_extra(opts, "bluesky", True), tag="referee",
                                   episodes=b.referee_episodes)
    return out


def evals(opts: Options) -> list:
    if not bluesky_installed():
        log.info("referee: skipped: BlueSky is not installed (pip install -e \".[bluesky]\")")
        return []
    return [ev for job in jobs(opts) for ev in _evals(opts, job).values()]


def _los(s: dict | None, key: str) -> str:
    return f"{s[key]:.3f}" if s and key in s else DASH


def report(opts: Options):
    published = paper()["policy_performance"]["D2MAV-A"]
    rows, table, commands = [], [], []
    installed = bluesky_installed()
    for job in jobs(opts):
        evs = _evals(opts, job) if installed else {}
        results = {k: eval_result(opts.out, ev) for k, ev in evs.items()}
        commands += [ev.command() for ev in evs.values()]
        for k in ("bluesky", "vector", "mvp"):
            r = results.get(k)
            for mode in (r["modes"] if r else []):
                s = r[mode]
                rows.append({"case": job.case, "seed": job.seed, "policy": "mvp" if k == "mvp" else "D2MAV-A",
                             "simulator": "bluesky" if k != "vector" else "vector", "mode": mode,
                             "episodes": s["episodes"], "score_mean": s["score_mean"], "score_std": s["score_std"],
                             "score_median": s["score_median"], "los_pairs_per_episode": s["los_pairs_per_episode"],
                             "bluesky_cd_los_pairs_per_episode": s.get("bluesky_cd_los_pairs_per_episode"),
                             "paper_mean": published[job.case]["mean"] if k != "mvp" else None})
                table.append([job.case, job.seed, "BlueSky MVP (speed only)" if k == "mvp" else "D2MAV-A",
                              "BlueSky" if k != "vector" else "fast backend", mode, score(s),
                              _los(s, "los_pairs_per_episode"), _los(s, "bluesky_cd_los_pairs_per_episode"),
                              score(published[job.case]) if k != "mvp" else DASH])
    b = opts.budget
    if not installed:
        sections = ["Skipped: BlueSky is not installed (`pip install -e \".[bluesky]\"`, then rerun this command)."]
    else:
        header = ["case", "seed", "policy", "simulator", "mode", "score", "LOS pairs / episode (project)",
                  "LOS pairs / episode (BlueSky CD)", "paper (BlueSky)"]
        sections = [f"- {b.referee_episodes} episodes per case and mode, flown by BlueSky (its LNAV and performance "
                    "model; the project's observation, reward and LOS on the traffic read back), and by the fast "
                    "backend on the same episodes (the same seed streams, one episode per process). BlueSky CD: "
                    "BlueSky's own conflict detection (state-based, 3 nm zone, every BlueSky step), counted "
                    "independently of the project's LOS.", "", md_table(header, table)]
    return write_outputs(opts, NAME, TITLE, rows or [{"status": "skipped: BlueSky not installed"}], sections, commands)
