"""Action distribution: decelerate / hold / accelerate fractions and speed changes per aircraft of D2MAV-A
against D2MAV (trained without a speed-change penalty, as in the paper), per case, from the performance
evaluations (the project's LOS convention)."""

from __future__ import annotations

from atc_torchrl.experiments.budgets import PAPER_NAME, Options
from atc_torchrl.experiments.evals import checkpoint_eval, eval_result
from atc_torchrl.experiments.jobs import Job, grid, labelled
from atc_torchrl.experiments.report import bars_png, folder, md_table, write_outputs

NAME = "actions"
TITLE = "Action distribution and speed changes: D2MAV-A against D2MAV"
VARIANTS = ("d2mav_a", "d2mav")
ACTIONS = ("decelerate", "hold", "accelerate")
MODES = ("greedy", "sampled")


def budget_text(opts: Options) -> str:
    return f"the performance evaluations of D2MAV-A and D2MAV ({opts.budget.eval_episodes} episodes per mode)"


def jobs(opts: Options) -> list[Job]:
    return grid(opts, variants=VARIANTS)


def evals(opts: Options) -> list:
    return [checkpoint_eval(opts, job) for job in jobs(opts)]


def report(opts: Options):
    d = folder(opts, NAME)
    rows, table, commands = [], [], []
    groups = [f"{c} s{s}" for c in opts.cases for s in opts.seeds]
    changes = {f"{PAPER_NAME[v]} {m}": [] for v in VARIANTS for m in MODES}
    manoeuvre_bars = {label: [] for label in changes}
    fractions = {PAPER_NAME[v]: {a: [] for a in ACTIONS} for v in VARIANTS}  # sampled mode
    for case in opts.cases:
        for seed in opts.seeds:
            for variant in VARIANTS:
                job = next(j for j in jobs(opts) if (j.case, j.seed, j.variant) == (case, seed, variant))
                ev = checkpoint_eval(opts, job)
                commands.append(ev.command())
                r = eval_result(opts.out, ev)
                for mode in MODES:
                    s = r[mode] if r else None
                    frac = s["action_fraction"] if s else {a: None for a in ACTIONS}
                    per_aircraft = s["speed_changes_per_aircraft"] if s else None
                    manoeuvres = s.get("speed_manoeuvres_per_aircraft") if s else None  # older evaluations: none
                    rows.append({"case": case, "seed": seed, "variant": variant, "psi": opts.psi(variant),
                                 "mode": mode, **{a: frac[a] for a in ACTIONS},
                                 "speed_changes_per_aircraft": per_aircraft,
                                 "speed_changes_per_episode": s["speed_changes_per_episode"] if s else None,
                                 "speed_manoeuvres_per_aircraft": manoeuvres,
                                 "score_mean": s["score_mean"] if s else None})
                    name = labelled(opts, job, PAPER_NAME[variant])
                    table.append([case, seed, name, f"{opts.psi(variant):g}", mode,
                                  *(f"{100 * frac[a]:.1f}" if s else None for a in ACTIONS),
                                  f"{per_aircraft:.3f}" if s else None,
                                  f"{manoeuvres:.3f}" if manoeuvres is not None else "not counted" if s else None,
                                  f"{s['score_mean']:.2f}" if s else None])
                    changes[f"{PAPER_NAME[variant]} {mode}"].append(per_aircraft)
                    manoeuvre_bars[f"{PAPER_NAME[variant]} {mode}"].append(manoeuvres)
                    if mode == "sampled":
                        for a in ACTIONS:
                            fractions[PAPER_NAME[variant]][a].append(frac[a])
    png = bars_png(d / "actions.png", groups,
                   [{"bars": changes, "ylabel": "speed changes per aircraft", "title": "speed changes (case, seed)"},
                    {"bars": manoeuvre_bars, "ylabel": "manoeuvres per aircraft", "title": "manoeuvres (case, seed)"}],
                   stacked=fractions, stacked_title="sampled actions")
    header = ["case", "seed", "variant", "psi", "mode", "decelerate %", "hold %", "accelerate %",
              "speed changes / aircraft", "manoeuvres / aircraft", "score"]
    notes = ["- Fractions of the active aircraft's actions over the evaluation episodes; a speed change is an "
             "action other than hold (counted by the environment per episode, the paper's R(a)); a manoeuvre is a run of "
             "one such advisory (decelerate for four steps, then hold: four speed changes, one manoeuvre), the "
             "clearances a controller would give. \"not counted\": an evaluation made before manoeuvres were.",
             f"- D2MAV-A trained with psi = {opts.psi('d2mav_a'):g}, D2MAV with psi = {opts.psi_baselines:g} "
             "(the paper: D2MAV had no speed-change penalty).",
             "- paper: its Figure \"Distribution of actions\" (bars, no numbers published) shows D2MAV-A holding "
             "far more often than D2MAV on every case, \"without sacrificing performance\".",
             "- Figure: speed changes per aircraft (left), manoeuvres per aircraft (middle), sampled-mode action "
             "fractions (right).", ""]
    return write_outputs(opts, NAME, TITLE, rows, [*notes, md_table(header, table), "", f"![actions]({png.name})"],
                         commands)
