"""The benchmark's outputs (experiments/benchmark.py): <out>/benchmark/benchmark.csv (a row per method, mode,
sector and traffic), benchmark.md (a table per density: each method's mean and spread over sectors, and its
gap to the oracle on the same episodes) and two figures: score against traffic, manoeuvres against score."""

from __future__ import annotations

from pathlib import Path

from atc_torchrl.experiments.report import DASH, _plt, _save, folder, md_table, write_csv

NAME = "benchmark"
ORACLE = "oracle"
# the metrics of a row: (CSV column, the summary's key); METRICS' keys, read with .get
METRICS = ("safe_pct", "los_per_100_aircraft", "speed_manoeuvres_per_aircraft", "speed_changes_per_aircraft",
           "delay_s_per_aircraft", "work_proxy_per_aircraft")
GROUPS = {"held-out": "Held-out generated sectors", "paper": "The paper's sectors"}


def label(method, mode: str) -> str:
    if method.bluesky:
        return f"{method.name} (BlueSky)"
    return method.name if mode == "scripted" else f"{method.name} {mode}"


def _metric(s: dict, key: str, aircraft: int):
    """A sector summary's metric; before the per-sector metrics existed, the two that follow from what it had."""
    v = s.get(key)
    if v is None and key == "safe_pct" and s.get("score_mean") is not None:
        v = 100.0 * s["score_mean"] / aircraft  # the score counts the aircraft that reached the goal with no LOS
    if v is None and key == "los_per_100_aircraft" and s.get("los_aircraft_per_episode") is not None:
        v = 100.0 * s["los_aircraft_per_episode"] / aircraft
    return v


def rows_of(ts: list, results: dict, aircraft: int) -> list[dict]:
    """A row per (method, mode, sector, traffic) with a result, the oracle's score and the gap to it beside."""
    rows = []
    for t in ts:
        r = results.get(t.ev.label)
        if r is None:
            continue
        names = t.sectors
        for mode in t.method.modes:
            s = r[mode]
            per = s["per_sector"] if len(names) > 1 else {names[0]: s}
            for name in names:
                x = per[name]
                rows.append({"method": label(t.method, mode), "mode": mode, "group": t.pool.group, "sector": name,
                             "traffic": t.traffic, "episodes": x.get("episodes"), "score_mean": x.get("score_mean"),
                             "score_std": x.get("score_std"),
                             **{k: _metric(x, k, aircraft) for k in METRICS},
                             "simulator": r.get("simulator"), "eval_seed": r.get("eval_seed"),
                             "task_wall_s": s.get("wall_s"), "evaluation": t.ev.label})
    oracle = {(r["group"], r["sector"], r["traffic"]): r["score_mean"] for r in rows if r["method"] == ORACLE}
    for r in rows:
        o = oracle.get((r["group"], r["sector"], r["traffic"]))
        r["oracle_score"] = o
        r["gap_to_oracle"] = None if o is None or r["score_mean"] is None else round(o - r["score_mean"], 4)
    return rows


def _stats(values) -> tuple | None:
    v = [x for x in values if x is not None]
    return (sum(v) / len(v), min(v), max(v)) if v else None


def _spread(values, digits: int = 2) -> str:
    s = _stats(values)
    if s is None:
        return DASH
    mean, lo, hi = s
    return f"{mean:.{digits}f}" if lo == hi else f"{mean:.{digits}f} ({lo:.{digits}f}–{hi:.{digits}f})"


def _mean(values, digits: int = 2) -> str:
    s = _stats(values)
    return DASH if s is None else f"{s[0]:.{digits}f}"


def density_table(rows: list[dict], order: list[str]) -> str:
    """One group at one traffic: a line per method, mean (min–max) over its sectors."""
    header = ["method", "sectors", "score", "safe %", "LOS / 100 aircraft", "manoeuvres / aircraft",
              "speed changes / aircraft", "delay s / aircraft", "gap to oracle (worst)", "sectors above oracle"]
    table = []
    for m in order:
        mine = [r for r in rows if r["method"] == m]
        if not mine:
            continue
        col = lambda k: [r[k] for r in mine]  # noqa: E731
        gaps = [g for g in col("gap_to_oracle") if g is not None]
        gap = DASH if not gaps or m == ORACLE else f"{sum(gaps) / len(gaps):.2f} ({max(gaps):.2f})"
        above = DASH if not gaps or m == ORACLE else sum(g < 0 for g in gaps)
        table.append([m, len(mine), _spread(col("score_mean")), _spread(col("safe_pct"), 1),
                      _mean(col("los_per_100_aircraft")), _mean(col("speed_manoeuvres_per_aircraft")),
                      _mean(col("speed_changes_per_aircraft")), _mean(col("delay_s_per_aircraft"), 1), gap, above])
    return md_table(header, table)


def above_oracle(rows: list[dict], limit: int = 40) -> list[str]:
    """The cells where a method scores above the oracle (issue 27's 'Done when' asks for each explained)."""
    hits = sorted((r for r in rows if r["gap_to_oracle"] is not None and r["gap_to_oracle"] < 0),
                  key=lambda r: r["gap_to_oracle"])
    if not rows or not any(r["method"] == ORACLE for r in rows):
        return ["No oracle results yet."]
    if not hits:
        return ["None: the oracle scores at least as well as every method on every cell it played."]
    lines = [md_table(["traffic", "sector", "method", "score", "oracle", "episodes"],
                      [[f"{r['traffic']:g}x", r["sector"], r["method"], f"{r['score_mean']:.2f}",
                        f"{r['oracle_score']:.2f}", r["episodes"]] for r in hits[:limit]])]
    if len(hits) > limit:
        lines.append(f"\nand {len(hits) - limit} more (benchmark.csv, gap_to_oracle < 0).")
    return lines


def _series(rows, m, key):
    """traffic -> (mean, min, max) over the method's sectors."""
    out = {}
    for x in sorted({r["traffic"] for r in rows}):
        s = _stats([r[key] for r in rows if r["method"] == m and r["traffic"] == x])
        if s is not None:
            out[x] = s
    return out


def _label(rows, m) -> str:
    """The method's name, with its sector count where it has not played every sector of the group yet (its mean
    is then over fewer sectors than the others')."""
    full = len({r["sector"] for r in rows})
    have = [len({r["sector"] for r in rows if r["method"] == m and r["traffic"] == x}) for x in {r["traffic"] for r in rows}]
    have = [h for h in have if h]
    return m if min(have, default=full) == full else f"{m} ({min(have)}-{max(have)} of {full} sectors)"


def _legend(fig, axes):
    """One legend for every panel's lines (a method may be missing from a panel)."""
    seen = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab.split(" (")[0], (h, lab))
    axes[-1].legend([h for h, _ in seen.values()], [lab for _, lab in seen.values()], loc="center left",
                    bbox_to_anchor=(1.01, 0.5), fontsize=7)


def figures(d: Path, rows: list[dict], order: list[str]) -> list[Path]:
    """score_vs_traffic.png (mean over sectors, min–max band) and manoeuvres_vs_score.png, a panel per group."""
    plt = _plt()
    groups = [g for g in GROUPS if any(r["group"] == g for r in rows)]
    if not groups:
        return []
    colors = plt.get_cmap("tab20")
    style = {m: (colors(i % 20), "--" if m.endswith("sampled") else "-") for i, m in enumerate(order)}
    out = []
    fig, axes = plt.subplots(1, len(groups), figsize=(7 * len(groups), 4.5), squeeze=False)
    for ax, g in zip(axes[0], groups):
        mine = [r for r in rows if r["group"] == g]
        for m in order:
            s = _series(mine, m, "score_mean")
            if s:
                xs = list(s)
                c, ls = style[m]
                ax.plot(xs, [v[0] for v in s.values()], marker="o", ms=3, color=c, ls=ls, label=_label(mine, m))
                ax.fill_between(xs, [v[1] for v in s.values()], [v[2] for v in s.values()], color=c, alpha=0.12)
        ax.set(xlabel="traffic (x the paper's arrival rate)", ylabel="score (mean over sectors; band: min–max)",
               title=GROUPS[g])
    _legend(fig, axes[0])
    out.append(_save(fig, d / "score_vs_traffic.png"))
    fig, axes = plt.subplots(1, len(groups), figsize=(7 * len(groups), 4.5), squeeze=False)
    for ax, g in zip(axes[0], groups):
        mine = [r for r in rows if r["group"] == g]
        for m in order:
            man, sc = _series(mine, m, "speed_manoeuvres_per_aircraft"), _series(mine, m, "score_mean")
            xs = [x for x in man if x in sc]
            if xs:
                c, ls = style[m]
                ax.plot([man[x][0] for x in xs], [sc[x][0] for x in xs], marker="o", ms=4, color=c, ls=ls,
                        label=_label(mine, m))
                for x in xs:
                    ax.annotate(f"{x:g}x", (man[x][0], sc[x][0]), fontsize=6, xytext=(2, 2), textcoords="offset points")
        ax.set(xlabel="speed manoeuvres per aircraft (mean over sectors)", ylabel="score (mean over sectors)",
               title=GROUPS[g])
    _legend(fig, axes[0])
    out.append(_save(fig, d / "manoeuvres_vs_score.png"))
    return out


def _pairing(ts: list, results: dict) -> list[str]:
    """A line for each sector (or pool) and traffic whose vector tasks did not all play the same episodes."""
    seeds = {}
    for t in ts:
        r = results.get(t.ev.label)
        if r is not None and not t.method.bluesky:
            seeds.setdefault((t.pool.case, t.traffic), set()).add(r.get("eval_seed"))
    return [f"- Not paired: case {c} at {x:g}x was played on {len(s)} episode streams." for (c, x), s in seeds.items()
            if len(s) > 1]


def write_report(opts, title: str, budget: str, traffic: tuple, aircraft: int, ts: list, results: dict,
                 home: str = NAME) -> Path:
    """The CSV, the Markdown and the figures of the tasks `ts` ({label: result} of those done), in <out>/<home>/."""
    d = folder(opts, home)
    rows = rows_of(ts, results, aircraft)
    write_csv(d / f"{NAME}.csv", rows or [{"status": "no evaluation done yet"}])
    order = list(dict.fromkeys(label(t.method, m) for t in ts for m in t.method.modes))
    order = [ORACLE] * (ORACLE in order) + [m for m in order if m != ORACLE]
    per_hour = {t.traffic: results[t.ev.label].get("arrivals_per_hour_per_route") for t in ts if t.ev.label in results}
    done = sum(t.ev.label in results for t in ts)
    text = [f"# {title}", "", f"{budget}.", "",
            f"{done} of {len(ts)} evaluations done" + ("." if done == len(ts) else
                                                       f"; rerun `{opts.command(NAME)}` to play the others."), "",
            "How to read: each cell is a method on a sector at a traffic, over fresh episodes that every method "
            "plays alike (the first episodes of an environment, which its seed alone fixes; "
            "BlueSky's MVP flies its own episodes, one at a time, on a subset of cells). score: aircraft reaching "
            f"their goal with no LOS, of {aircraft}; safe %: the same as a share of aircraft; manoeuvres: runs "
            "of one non-hold advisory; delay: time flown beyond the route at the entry speed. Each line gives "
            "the mean over the sectors of the group, (min–max) where they differ; gap to oracle: the oracle's "
            "score minus the method's on the same sector and episodes, mean over sectors (worst sector); "
            "sectors above oracle: where the method scored more (listed below, each to be explained).",
            *_pairing(ts, results), ""]
    for x in traffic:
        ph = per_hour.get(x)
        text += [f"## Traffic {x:g}x" + (f" ({ph[0]:g} aircraft/h per route)" if ph else ""), ""]
        for g, title in GROUPS.items():
            mine = [r for r in rows if r["group"] == g and r["traffic"] == x]
            if mine:
                n = len({r["sector"] for r in mine})
                text += [f"### {title} ({n})", "", density_table(mine, order), ""]
    text += ["## Where a method scores above the oracle", "", *above_oracle(rows), ""]
    pngs = figures(d, rows, order)
    if pngs:
        text += ["## Figures", "", *[f"![{p.stem}]({p.name})\n" for p in pngs]]
    text += ["## Commands", "", "```bash", opts.command(NAME), "```", "",
             f"Made of (each one resumable; kept in evals/{home}/<method>/<sector>_<traffic>x/ with its args.json):",
             "", "```bash", *[t.ev.command() for t in ts], "```", ""]
    (d / f"{NAME}.md").write_text("\n".join(text))
    return d / f"{NAME}.md"

