"""Run experiments: their training jobs first (each once, shared between experiments), then their
evaluations (each once), then each writes its report. `status` is what `list` prints."""

from __future__ import annotations

import logging
from pathlib import Path

from atc_torchrl.experiments import registry
from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.evals import eval_result, run_evals
from atc_torchrl.experiments.jobs import job_state, run_jobs, status_text

log = logging.getLogger("atc_torchrl")

# name -> module, in the registry's order (`all` runs them in it: every job is trained once, before any evaluation)
EXPERIMENTS = {name: registry.load(name) for name in registry.EXPERIMENTS}


def run(names: list[str], opts: Options) -> int:
    """-> exit code: 0 when every job and evaluation is done, 1 when some failed (reports are written anyway)."""
    mods = [EXPERIMENTS[n] for n in names]
    jobs = [j for m in mods for j in m.jobs(opts)]
    log.info("%s: %d training jobs in %s (%s)", ", ".join(names), len({j.name for j in jobs}), opts.out,
             opts.budget.describe())
    if opts.run:
        ok = run_jobs(opts, jobs) if opts.train else _trained(opts, jobs)
        evals = [e for m in mods for e in m.evals(opts) if opts.train or e.source is None or ok.get(e.source)]
        ok = run_evals(opts, evals, ok)
    else:
        ok = {}  # --report-only
    for m in mods:
        path = m.report(opts)
        log.info("%s: wrote %s", m.NAME, path)
    failed = sorted(k for k, v in ok.items() if not v)
    if failed:
        log.info("%d of %d tasks failed: %s (rerun the same command to retry them)", len(failed), len(ok),
                 ", ".join(failed))
    return 1 if failed else 0


def _trained(opts: Options, jobs: list) -> dict[str, bool]:
    """--no-train: {name: True} of the jobs that are done; the others are left as they are (their evaluations
    too), not counted as failures."""
    ok = {}
    for job in {j.name: j for j in jobs}.values():
        if job_state(opts.out, job) == "done":
            ok[job.name] = True
        else:
            log.info("job %s: %s; not trained (--no-train)", job.name, status_text(opts, job))
    return ok


def status(opts: Options) -> str:
    """Each experiment, its budget, and what it has done so far in opts.out."""
    lines = [f"{opts.budget.describe()}; outputs in {opts.out}"]
    for name, m in EXPERIMENTS.items():
        jobs = {j.name: j for j in m.jobs(opts)}
        states = [job_state(opts.out, j) for j in jobs.values()]
        counts = ", ".join(f"{states.count(s)} {s}" for s in ("done", "resumable", "new", "stale") if s in states)
        evals = {e.label: e for e in m.evals(opts)}
        current = sum(eval_result(opts.out, e) is not None for e in evals.values())
        md = Path(opts.out) / name / f"{name}.md"
        lines += [f"{name:<12} {m.TITLE}",
                  f"{'':<12} {len(jobs)} jobs ({counts or 'none'}); {current} / {len(evals)} evaluations current; "
                  f"report {'written: ' + str(md) if md.is_file() else 'not written yet'}"]
        lines.append(f"{'':<12} {m.budget_text(opts)}")
    return "\n".join(lines)
