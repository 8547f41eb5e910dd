"""What an experiment writes: <out>/<name>/<name>.csv, <name>.md (a Markdown table with the paper's figure
beside ours, the budget and the commands stated) and PNG figures. The paper's figures are read from
docs/reference/paper_results.yaml."""

from __future__ import annotations

import csv
import functools
import json
from pathlib import Path

import atc_torchrl

PAPER_RESULTS = Path(atc_torchrl.__file__).resolve().parents[1] / "docs" / "reference" / "paper_results.yaml"
DASH = "—"


@functools.lru_cache(maxsize=1)
def paper() -> dict:
    import yaml

    return yaml.safe_load(PAPER_RESULTS.read_text())


def write_json(path: Path, obj) -> dict:
    """Atomic: a file that exists is complete (a done job is one whose result.json exists); NaN -> null."""
    from atc_torchrl.utils.report import _clean

    obj = _clean(obj)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)
    return obj


def score(summary: dict | None, digits: int = 2) -> str:
    """mean +- std (median) of a summary (ours or the paper's), or a dash."""
    if not summary:
        return DASH
    mean, std, median = (summary.get(k, summary.get(f"score_{k}")) for k in ("mean", "std", "median"))
    return f"{mean:.{digits}f} ± {std:.{max(digits, 3) if std < 1 else digits}f} ({median:g})"


def md_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(DASH if v is None else str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict]) -> Path:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerows(rows)
    return path


def write_outputs(opts, name: str, title: str, rows: list[dict], sections: list[str], commands: list[str]) -> Path:
    """<out>/<name>/<name>.csv and .md: the title, the budget, the sections (tables, figures, notes), the
    commands (the experiment's, then the runs and evaluations it is made of)."""
    d = folder(opts, name)
    write_csv(d / f"{name}.csv", rows)
    text = [f"# {title}", "", f"{opts.budget.describe()}; seeds {', '.join(map(str, opts.seeds))}.", "",
            *sections, "", "## Commands", "", "```bash", opts.command(name), "```", "",
            "Made of (each one resumable; evaluations kept in evals/<label>/ with their args.json):", "",
            "```bash", *commands, "```", ""]
    (d / f"{name}.md").write_text("\n".join(text))
    return d / f"{name}.md"


def folder(opts, name: str) -> Path:
    d = Path(opts.out) / name
    d.mkdir(parents=True, exist_ok=True)
    return d


# ----- figures ----------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _plt().close(fig)
    return Path(path)


def curves_png(path: Path, curves: dict, window: int, optimum: float, title: str, marks: dict | None = None) -> Path:
    """Rolling means (window episodes) of score sequences, one line each; marks: label -> converged episode."""
    import torch

    from atc_torchrl.evaluation.plots import rolling

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, scores in curves.items():
        if len(scores):
            s = torch.as_tensor(scores)
            line, = ax.plot(torch.arange(1, len(s) + 1), rolling(s, window), lw=1.5, label=label)
            at = (marks or {}).get(label)
            if at:
                ax.axvline(at, color=line.get_color(), ls=":", lw=1)
    ax.axhline(optimum, color="grey", ls="--", lw=1, label="optimum")
    ax.set(xlabel="training episode", ylabel=f"{window}-episode rolling mean score", title=title)
    ax.set_ylim(0, optimum + 1)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def lines_png(path: Path, panels: list[dict], title: str, columns: int | None = None) -> Path:
    """Panels of lines, `columns` to a row (default: all in one row); each panel: series (label -> (xs, ys);
    labels ending in 'sampled' are dashed), xlabel, ylabel and optionally ylim."""
    plt = _plt()
    columns = min(columns or len(panels), len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(6 * columns, 4 * rows), squeeze=False)
    for ax, panel in zip(axes.flat, panels):
        for label, (xs, ys) in panel["series"].items():
            ax.plot(xs, ys, marker="o", ms=3, ls="--" if label.endswith("sampled") else "-", label=label)
        ax.set(xlabel=panel["xlabel"], ylabel=panel["ylabel"])
        if panel.get("ylim"):
            ax.set_ylim(*panel["ylim"])
        ax.legend(loc="best", fontsize=8)
    for ax in axes.flat[len(panels):]:
        ax.set_axis_off()
    fig.suptitle(title)
    return _save(fig, path)


def bars_png(path: Path, groups: list[str], panels: list[dict], stacked: dict | None = None,
             stacked_title: str = "action fractions") -> Path:
    """Grouped bars, side-by-side panels: groups along x; each panel: bars (label -> one value per group),
    ylabel and title. stacked: a last panel, label -> {segment: values per group}, drawn as stacked bars
    (e.g. action fractions)."""
    import numpy as np

    plt = _plt()
    count = len(panels) + bool(stacked)
    fig, axes = plt.subplots(1, count, figsize=(6 * count, 4), squeeze=False)
    x = np.arange(len(groups))
    for ax, panel in zip(axes[0], panels):
        bars = panel["bars"]
        width = 0.8 / max(len(bars), 1)
        for i, (label, values) in enumerate(bars.items()):
            ax.bar(x + i * width, [np.nan if v is None else v for v in values], width, label=label)
        ax.set_xticks(x + width * (len(bars) - 1) / 2, groups)
        ax.set(ylabel=panel["ylabel"], title=panel["title"])
        ax.legend(fontsize=8)
    if stacked:
        ax = axes[0, -1]
        width = 0.8 / max(len(stacked), 1)
        for i, (label, segments) in enumerate(stacked.items()):
            bottom = np.zeros(len(groups))
            for j, (segment, values) in enumerate(segments.items()):
                v = np.array([np.nan if a is None else a for a in values], dtype=float)
                ax.bar(x + i * width, v, width, bottom=bottom, color=f"C{j}", edgecolor="white",
                       label=segment if i == 0 else None, hatch="" if i == 0 else "//")
                bottom = bottom + np.nan_to_num(v)
        ax.set_xticks(x + width * (len(stacked) - 1) / 2, groups)
        names = " | ".join(f"{k}{'' if i == 0 else ' (hatched)'}" for i, k in enumerate(stacked))
        ax.set(ylabel="fraction of actions", title=f"{stacked_title}: {names}")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    return _save(fig, path)
