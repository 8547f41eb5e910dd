"""A sweep's summary across its jobs, written into the sweep dir: summary.csv and summary.md (each job's
overrides and result) and learning_curves.png (every job's training rolling score against its episodes).

A job is a folder under the sweep dir holding .hydra/overrides.yaml (Hydra writes it before the job runs);
its result is its result.json (train.py writes it at the end), its curve its csv/<run>/scalars/ episode log
(the Trainer's CSVLogger: one "iteration,value" row per update for `episodes` and `score_rolling`). A job that
failed, was interrupted or still runs has no result.json: its row says so and keeps its curve so far.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from atc_torchrl.errors import ConfigError

RESULT_COLUMNS = ("status", "score_rolling", "converged_at_episode", "eval_greedy", "eval_sampled", "wall_s",
                  "episodes")
FILES = ("summary.csv", "summary.md", "learning_curves.png")
_UNSAFE = re.compile(r"[^A-Za-z0-9._+\-]")  # anything else in a folder name's key or value becomes "-"
_INT = re.compile(r"[+-]?\d+")


@dataclass
class Job:
    dir: Path
    num: int
    overrides: dict  # key -> value, as the job's .hydra/overrides.yaml gives them (leading +/~ dropped)
    result: dict = field(default_factory=dict)  # RESULT_COLUMNS
    aircraft: int | None = None
    curve: tuple = ((), ())  # (episodes, rolling score) per logged update


def short_float(x: float) -> str:
    """x to 3 significant digits, in the shorter of fixed and scientific notation: 1e-4, 7.71e-4, 0.95, 1.23e3."""
    forms = [f"{x:.3g}", f"{x:.2e}"]
    for i, f in enumerate(forms):
        mantissa, e, exp = f.partition("e")
        if "." in mantissa:
            mantissa = mantissa.rstrip("0").rstrip(".")
        forms[i] = f"{mantissa}e{int(exp)}" if e else mantissa
    return min(forms, key=len)


def short_value(value: str) -> str:
    """A number that is not an integer (an optuna sample, a learning rate) as short_float; any other as written."""
    value = str(value)
    if not _INT.fullmatch(value):
        try:
            x = float(value)
        except ValueError:
            x = None
        if x is not None and math.isfinite(x):
            value = short_float(x)
    return safe_name(value)


def safe_name(text: str) -> str:
    return _UNSAFE.sub("-", text)


def parse_override(text: str) -> tuple[str, str | None]:
    """"+case=A" -> ("case", "A"); a deletion ("~seed") -> ("seed", None)."""
    key, sep, value = str(text).partition("=")
    return key.lstrip("+~"), (value if sep else None)


def find_jobs(sweep_dir: Path) -> list[Job]:
    """The sweep's jobs, by job number; a folder that is no sweep dir is one ConfigError."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ConfigError(f"{sweep_dir} is not a folder: pass a sweep dir (hydra.sweep.dir, e.g. "
                          f"multirun/<date>/<time>)")
    # a job folder directly under the sweep dir, or one level down (a subdir pattern with a "/")
    marks = sorted([*sweep_dir.glob("*/.hydra/overrides.yaml"), *sweep_dir.glob("*/*/.hydra/overrides.yaml")])
    if not marks:
        raise ConfigError(f"{sweep_dir} holds no sweep job (no <job>/.hydra/overrides.yaml under it): pass the "
                          f"folder that holds a sweep's job folders (hydra.sweep.dir, e.g. multirun/<date>/<time>)")
    jobs = [read_job(m.parent.parent, i) for i, m in enumerate(marks)]
    return sorted(jobs, key=lambda j: (j.num, j.dir.name))


def _yaml(path: Path):
    try:
        return yaml.safe_load(path.read_text()) if path.is_file() else None
    except (OSError, yaml.YAMLError):
        return None


def read_job(job_dir: Path, fallback_num: int) -> Job:
    overrides = {k: "(deleted)" if v is None else v
                 for k, v in map(parse_override, _yaml(job_dir / ".hydra" / "overrides.yaml") or [])}
    hydra_cfg = (_yaml(job_dir / ".hydra" / "hydra.yaml") or {}).get("hydra", {})
    num = (hydra_cfg.get("job") or {}).get("num")
    cfg = _yaml(job_dir / ".hydra" / "config.yaml") or {}
    aircraft = (cfg.get("env") or {}).get("aircraft")
    job = Job(job_dir, num if isinstance(num, int) else fallback_num, overrides,
              aircraft=aircraft if isinstance(aircraft, int) else None)
    job.result = read_result(job_dir / "result.json")
    job.curve = read_curve(job_dir / "csv")
    return job


def read_result(path: Path) -> dict:
    try:
        r = json.loads(path.read_text())
    except FileNotFoundError:
        return {"status": "no result.json (failed, interrupted or running)"}
    except (OSError, ValueError) as exc:
        return {"status": f"unreadable result.json ({type(exc).__name__})"}
    ev = r.get("eval") or {}
    mean = lambda mode: (ev.get(mode) or {}).get("score_mean")  # noqa: E731
    return {"status": "done", "score_rolling": r.get("score_rolling"),
            "converged_at_episode": r.get("converged_at_episode"), "eval_greedy": mean("greedy"),
            "eval_sampled": mean("sampled"), "wall_s": r.get("wall_s"), "episodes": r.get("episodes")}


def _scalars(path: Path) -> dict[int, float]:
    rows = {}
    try:
        with path.open(newline="") as f:
            for row in csv.reader(f):
                if len(row) == 2:
                    try:
                        rows[int(float(row[0]))] = float(row[1])
                    except ValueError:  # a header or a row cut by an interrupted write
                        continue
    except OSError:
        pass
    return rows


def read_curve(csv_dir: Path) -> tuple:
    """(episodes, rolling score) at each logged update with a finite score, from the first run's CSV log."""
    for scalars in sorted(csv_dir.glob("*/scalars")):
        eps, score = _scalars(scalars / "episodes.csv"), _scalars(scalars / "score_rolling.csv")
        steps = sorted(s for s in score if s in eps and math.isfinite(score[s]))
        if steps:
            return tuple(eps[s] for s in steps), tuple(score[s] for s in steps)
    return (), ()


def override_keys(jobs: list[Job]) -> tuple[list[str], dict]:
    """The keys whose values differ between jobs (in first-seen order) and the overrides common to all."""
    keys = list(dict.fromkeys(k for j in jobs for k in j.overrides))
    varying = [k for k in keys if len({j.overrides.get(k) for j in jobs}) > 1]
    common = {k: jobs[0].overrides[k] for k in keys if k not in varying}
    return varying, common


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_csv(jobs: list[Job], path: Path) -> Path:
    keys = list(dict.fromkeys(k for j in jobs for k in j.overrides))
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["job", "dir", *keys, *RESULT_COLUMNS])
        for j in jobs:
            w.writerow([j.num, j.dir.name, *(j.overrides.get(k, "") for k in keys),
                        *(_cell(j.result.get(c)) for c in RESULT_COLUMNS)])
    return path


def write_markdown(jobs: list[Job], path: Path, sweep_dir: Path) -> Path:
    varying, common = override_keys(jobs)
    done = [j for j in jobs if j.result.get("score_rolling") is not None]
    lines = [f"# Sweep {sweep_dir}", "",
             f"{len(jobs)} jobs, {len(done)} with a result."
             + (f" Common overrides: `{' '.join(f'{k}={v}' for k, v in common.items())}`." if common else "")]
    best = _yaml(sweep_dir / "optimization_results.yaml")  # the optuna sweeper's
    if isinstance(best, dict) and "best_params" in best:
        lines.append(f"Optuna's best value {best.get('best_value')} with `{best['best_params']}`.")
    if done:
        top = max(done, key=lambda j: j.result["score_rolling"])
        lines.append(f"Best rolling score: job {top.num} ({top.dir.name}), {_cell(top.result['score_rolling'])}.")
    head = ["job", *varying, *RESULT_COLUMNS[1:], "status"]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for j in jobs:
        row = [j.num, *(short_value(j.overrides.get(k, "")) for k in varying),
               *(j.result.get(c) for c in RESULT_COLUMNS[1:]), j.result.get("status")]
        lines.append("| " + " | ".join(_cell(v).replace("|", "\\|") for v in row) + " |")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_curves(jobs: list[Job], path: Path, legend_max: int = 10) -> Path:
    """Every job's rolling score against its training episodes; the best `legend_max` jobs are named."""
    from atc_torchrl.evaluation.plots import plt  # matplotlib with the Agg backend

    varying, _ = override_keys(jobs)
    ranked = sorted(jobs, key=lambda j: -(j.result.get("score_rolling") or -math.inf))
    named = {id(j) for j in ranked[:legend_max]}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j in jobs:
        if not j.curve[0]:
            continue
        label = (f"{j.num}: " + ", ".join(f"{k}={short_value(j.overrides.get(k, ''))}" for k in varying)).rstrip(": ")
        ax.plot(j.curve[0], j.curve[1], lw=1.5 if id(j) in named else 0.8, alpha=1.0 if id(j) in named else 0.4,
                label=label if id(j) in named else None)
    for n in sorted({j.aircraft for j in jobs if j.aircraft}):
        ax.axhline(n, color="grey", ls="--", lw=1)  # the optimum: every aircraft reaches its goal without LOS
    ax.set(xlabel="training episode", ylabel="rolling score (aircraft at goal without LOS)",
           title=f"{len(jobs)} sweep jobs")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summarize(sweep_dir: str | Path) -> list[Path]:
    """summary.csv, summary.md and learning_curves.png written into `sweep_dir` (rebuilt if there)."""
    sweep_dir = Path(sweep_dir)
    jobs = find_jobs(sweep_dir)
    return [write_csv(jobs, sweep_dir / FILES[0]), write_markdown(jobs, sweep_dir / FILES[1], sweep_dir),
            write_curves(jobs, sweep_dir / FILES[2])]
