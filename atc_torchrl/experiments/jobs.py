"""Training jobs: (variant, case, seed, overrides) in a stable folder <out>/runs/<variant>_<case>_s<seed>[_tag]/.

A job whose result.json exists is done (skipped); one whose checkpoints/last.pt exists is resumed (resume=,
which continues counters, optimiser, RNG streams and episodes); otherwise it starts. A done job keeps its
weights-only weights/last.pt (and best.pt where it differs), the files the repository tracks: checkpoints/,
its training state, stays out of the history (docs/experiments.md). Each runs through the
project's own config composition (conf/ with Hydra's compose API, to_train_config) and
atc_torchrl.training.trainer.train, in this process (jobs=1) or in spawned worker processes, each with the
usable cores / jobs torch threads (one each for two jobs on two cores). A job that fails is one line; the others go on.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.pool import Outcome, execute
from atc_torchrl.experiments.report import write_json
from atc_torchrl.experiments.ship import WEIGHTS, keep_weights
from atc_torchrl.training.trainer import Hook

log = logging.getLogger("atc_torchrl")

PROGRESS_S = 60.0  # seconds between a running job's progress lines
SLOW_VARIANTS = ("d2mav", "d2mav_time")  # run last (run_jobs)


@dataclass(frozen=True)
class Job:
    variant: str
    case: str
    seed: int
    overrides: tuple  # Hydra overrides of conf/config.yaml (train.py's syntax), without resume=
    tag: str = ""
    after: str | None = None  # a job that must be done first (its weights start this one: init_from=)

    @property
    def name(self) -> str:
        return f"{self.variant}_{self.case}_s{self.seed}" + (f"_{self.tag}" if self.tag else "")

    def identity(self) -> dict:
        """What makes two jobs the same run (paths left out: an output folder may move between sessions)."""
        return {"name": self.name, "after": self.after,
                "overrides": [o for o in self.overrides if not o.startswith("init_from=")]}

    def command(self, out: Path) -> str:
        """The equivalent train.py command."""
        return "python train.py " + " ".join([*self.overrides, f"hydra.run.dir={run_dir(out, self.name)}"])


def run_dir(out: Path, name: str) -> Path:
    return Path(out) / "runs" / name


def weights_file(out: Path, name: str, weights: str = "last") -> Path:
    """A done job's weights-only file (what its evaluations play and init_from= starts from)."""
    return run_dir(out, name) / WEIGHTS / f"{weights}.pt"


def training_job(opts: Options, variant: str, case: str, seed: int, tag: str = "", init_from: "Job | None" = None,
                 extra: tuple[str, ...] = ()) -> Job:
    """The job of a variant on a case, trained as the paper trained it (baselines: psi = opts.psi_baselines);
    `extra`: overrides of its own (give it a `tag` too: they make another job)."""
    b = opts.budget
    psi = opts.psi(variant)
    overrides = [f"+case={case}", f"model={variant}", f"seed={seed}", f"env.aircraft={b.aircraft}",
                 f"train.episodes={b.episodes[case]}", "convergence.stop=true", f"convergence.window={b.window}",
                 "train.eval_episodes=0", "threads=1", "logger.wandb.enabled=false", *b.train]
    if variant != "d2mav_a":
        overrides.append(f"env.reward.psi={psi:g}")
        if psi != 0:  # not the paper's setting: a folder of its own
            tag = "_".join(filter(None, [tag, f"psi{psi:g}"]))
    overrides += extra
    if init_from is not None:
        overrides.append(f"init_from={weights_file(opts.out, init_from.name)}")
    return Job(variant, case, seed, tuple(overrides), tag, init_from.name if init_from else None)


def load_result(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def job_result(out: Path, job: Job) -> dict | None:
    """The finished job's result.json (the trainer's result plus the job's identity), or None."""
    return load_result(run_dir(out, job.name) / "result.json")


def job_status(out: Path, job: Job) -> tuple[str, dict | None]:
    """(job_state, its result.json or None), the file read once."""
    d = run_dir(out, job.name)
    result = load_result(d / "result.json")
    resumable = "resumable" if (d / "checkpoints" / "last.pt").is_file() else "new"
    if result is None:
        return resumable, None
    if result.get("job") == job.identity():
        return "done", result
    if _budget_free(result.get("job") or {}) != _budget_free(job.identity()):
        return "stale", result
    done = result.get("converged_at_episode") or result["episodes"] >= job_budget(job)
    return ("done" if done else resumable), result


def job_state(out: Path, job: Job) -> str:
    """done | stale (done, with other settings) | resumable | new. A done job whose settings differ only in a
    larger episode budget, and which has not converged, is resumable: a budget raised later extends it."""
    return job_status(out, job)[0]


def job_budget(job: Job) -> int:
    """The job's training episode budget (its train.episodes=)."""
    return next(int(o.split("=", 1)[1]) for o in job.overrides if o.startswith("train.episodes="))


def _budget_free(identity: dict) -> dict:
    return {**identity, "overrides": [o for o in identity.get("overrides", []) if not o.startswith("train.episodes=")]}


class Progress(Hook):
    """A line per job every PROGRESS_S seconds (worker processes run without progress bars)."""

    def __init__(self, name: str, budget: int):
        self.name, self.budget, self.t = name, budget, time.monotonic()

    def on_phase_end(self, trainer, phase, value):
        if phase == "log" and time.monotonic() - self.t >= PROGRESS_S:
            self.t = time.monotonic()
            t = trainer.tracker
            log.info("job %s: %d / %d episodes, rolling score %.3f, %.0f s", self.name, t.episodes, self.budget,
                     t.rolling(), trainer.counters["wall_s"])


def summary_line(result: dict) -> str:
    n = result["episodes"]
    conv = result.get("converged_at_episode")
    what = f"converged at episode {conv:,}" if conv else f"not converged within {n:,} episodes"
    return f"{what}, rolling score {result['score_rolling']:.2f}, {result['wall_s']:.0f} s"


def _train(job: Job, out: str, threads: int = 1) -> Outcome:
    """Run one job (in this process or a worker): compose conf/ with its overrides, train, write result.json.
    `threads`: its torch threads, in place of the job's threads=1 (a speed, not a setting of the run: the job's
    identity keeps threads=1, so a run resumed with another count is the same job)."""
    from atc_torchrl.commands.app import CONF, compose_config, compose_error
    from atc_torchrl.config import to_train_config
    from atc_torchrl.errors import ConfigError
    from atc_torchrl.training.trainer import train

    d = run_dir(Path(out), job.name)
    last = d / "checkpoints" / "last.pt"
    overrides = [f"threads={threads}" if o.startswith("threads=") else o for o in job.overrides]
    if last.is_file():  # resume continues the job's own weights: its init_from= applied when it started
        overrides = [o for o in overrides if not o.startswith("init_from=")] + [f"resume={last}"]
    elif (done := load_result(d / "result.json")) is not None:  # a raised budget on a done job
        return Outcome(job.name, False, f"error: {d} is done at {done['episodes']:,} episodes and its training "
                       "state (checkpoints/last.pt) is not kept: put it back to extend the job (docs/experiments.md), "
                       "or delete the folder to train it anew")
    try:
        cfg = compose_config(overrides, "config", CONF)
    except Exception as exc:  # Hydra's override errors
        return Outcome(job.name, False, f"bad overrides: {compose_error(exc)}")
    log.info("job %s: %s (%d torch thread%s)", job.name, f"resumed from {last}" if last.is_file() else "started",
             threads, "s" * (threads > 1))
    try:
        cfg = to_train_config(cfg)
        result = train(cfg, d, hooks=[Progress(job.name, cfg.train.episodes)])
    except ConfigError as exc:
        return Outcome(job.name, False, f"error: {exc}")
    result = write_json(d / "result.json", {"job": job.identity(), **result})
    keep_weights(d)
    return Outcome(job.name, True, summary_line(result))


def run_jobs(opts: Options, jobs: list[Job]) -> dict[str, bool]:
    """Run the jobs not yet done (each once, dependencies first) -> {name: done}."""
    unique = {j.name: j for j in jobs}
    ok, todo = {}, []
    for name, job in unique.items():
        state = job_state(opts.out, job)
        if state == "done":
            ok[name] = True
            log.info("job %s: done (%s), skipped", name, summary_line(job_result(opts.out, job)))
        elif state == "stale":
            ok[name] = False
            log.info("%s: failed: %s holds a run with other settings; delete that folder or give another "
                     "--out", name, run_dir(opts.out, name))
        else:
            todo.append(job)
    if todo:
        # The LSTM variants train ~4x slower than the others (their update): the others first, so that a
        # session that ends early has finished as many jobs as it could (the tables keep the paper's order).
        todo.sort(key=lambda j: j.variant in SLOW_VARIANTS)
        if opts.jobs > 1:
            os.environ["TQDM_DISABLE"] = "1"  # the workers' progress is the jobs' periodic lines
        ok.update(execute(todo, opts.jobs, lambda j: (_train, (j, str(opts.out), opts.threads)), lambda j: j.after, ok))
    return ok


def grid(opts: Options, variants=None, cases=None) -> list[Job]:
    """The jobs of every variant x case x seed (default: the command's)."""
    return [training_job(opts, v, c, s) for v in (variants or opts.variants) for c in (cases or opts.cases)
            for s in opts.seeds]


def training_scores(out: Path, job: Job) -> list[int]:
    """The job's training episode scores in the paper's order (the tracker of its last.pt, or of its
    weights/last.pt once the training state is gone); [] before any."""
    from atc_torchrl.checkpoint import load_checkpoint
    from atc_torchrl.errors import ConfigError

    path = run_dir(out, job.name) / "checkpoints" / "last.pt"
    path = path if path.is_file() else weights_file(out, job.name)
    try:
        return load_checkpoint(path)["tracker"]["stats"]["score"].tolist()
    except (ConfigError, KeyError):
        return []


def status_text(opts: Options, job: Job) -> str:
    """A job's cell in the reports: converged_text when done, else how far its training is."""
    state, result = job_status(opts.out, job)
    if state == "done":
        return converged_text(result)
    if state == "stale":
        return "its folder holds a run with other settings"
    scores = training_scores(opts.out, job)
    if not scores:
        return "not started"
    last = scores[-opts.budget.window:]
    return f"in training: {len(scores):,} of {job_budget(job):,} episodes (rolling {sum(last) / len(last):.2f})"


def labelled(opts: Options, job: Job | None, label: str) -> str:
    """A report row's name: the label, with how far its training is when the job is not done."""
    if job is None or job_state(opts.out, job) == "done":
        return label
    return f"{label}: {status_text(opts, job)}"


def converged_text(result: dict | None) -> str:
    """'1,076' or 'not within 4,000 (rolling 29.1)' for a done job; a dash for none."""
    if not result:
        return "—"
    if result.get("converged_at_episode"):
        return f"{result['converged_at_episode']:,}"
    return f"not within {result['episodes']:,} (rolling {result['score_rolling']:.2f})"
