"""Evaluations: each one a `python -m atc_torchrl evaluate` command line, run through that CLI (in this
process or a worker), its result kept in <out>/evals/<label>/ (result.json, episodes.csv, args.json).

An evaluation is done when its args.json records the same arguments and the same training iteration of the
checkpoint it played (a job resumed and trained further is evaluated again); otherwise it runs.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.jobs import Job, job_result, load_result, run_dir, weights_file
from atc_torchrl.experiments.pool import Outcome, execute
from atc_torchrl.experiments.report import write_json
from atc_torchrl.experiments.ship import WEIGHTS

log = logging.getLogger("atc_torchrl")

# The two LOS conventions of the performance table: the project's physical default, and the authors' (LOS
# with the nearest selected intruder at the decision instants, intruders by the paper's selection rule alone)
CONVENTIONS = {"project": (), "paper": ("env.los_mode=instant_relevant", "env.selection.radius_nm=0")}


@dataclass(frozen=True)
class Eval:
    label: str  # its folder under <out>/evals/
    argv: tuple  # the arguments of python -m atc_torchrl evaluate
    source: str | None = None  # the job whose checkpoint it plays (done first)

    @property
    def name(self) -> str:
        return f"eval {self.label}"

    def command(self) -> str:
        return "python -m atc_torchrl evaluate " + " ".join(self.argv)


def bluesky_installed() -> bool:
    return importlib.util.find_spec("bluesky") is not None


# BlueSky evaluations play one episode stream in one process, whatever --jobs: with workers=W the episodes
# are W other seed streams, so a result would depend on the machine's process count (and `all --jobs 2` would
# redo what `--jobs 1` did). --jobs runs several such evaluations side by side instead.
BLUESKY_WORKERS = ("workers=1", "num_envs=1")


def eval_dir(out: Path, label: str) -> Path:
    return Path(out) / "evals" / label


def weights_path(out: Path, job: Job, weights: str = "last") -> Path:
    return weights_file(out, job.name, weights)


def best_differs(out: Path, job: Job) -> bool:
    """Whether the job's best.pt holds other weights than its last.pt (chosen at an earlier iteration)."""
    r = job_result(out, job) or {}
    best = r.get("best") or {}
    return bool(best.get("path")) and best.get("iteration") != r.get("iterations")


def checkpoint_eval(opts: Options, job: Job, weights: str = "last", setting: str = "project", extra=(),
                    tag: str = "", episodes: int | None = None) -> Eval:
    """A job's checkpoint on fresh episodes (budget.eval_episodes), greedy and sampled (unless `extra` says)."""
    b = opts.budget
    argv = (f"checkpoint={weights_path(opts.out, job, weights)}", f"episodes={episodes or b.eval_episodes}", *b.eval,
            *CONVENTIONS[setting], *extra)
    return Eval(f"{job.name}_{weights}_{setting}" + (f"_{tag}" if tag else ""), argv, job.name)


def scripted_eval(opts: Options, policy: str, case: str, setting: str = "project", extra=(), tag: str = "",
                  episodes: int | None = None) -> Eval:
    b = opts.budget
    argv = (f"policy={policy}", f"case={case}", f"aircraft={b.aircraft}", f"episodes={episodes or b.eval_episodes}",
            *b.eval,
            *CONVENTIONS[setting], *extra)
    return Eval(f"{policy}_{case}_{setting}" + (f"_{tag}" if tag else ""), argv)


def scripted_policies(bluesky: bool) -> list[str]:
    """The scripted policies of models/registry.py; those that need BlueSky (mvp) only when `bluesky`; not the
    offline oracle (seconds an episode; the benchmark plays it)."""
    from atc_torchrl.models.registry import SCRIPTED

    return [name for name, p in SCRIPTED.items() if (bluesky or p.simulator != "bluesky") and not p.offline]


# A job's weights in the output folder, from its runs/ folder on (the greedy .*/ takes the last runs/ in the path)
_RUN_CHECKPOINT = re.compile(r"^checkpoint=(?:.*/)?runs/([^/]+)/(?:checkpoints|weights)/([^/]+\.pt)$")


def _portable(argv) -> list[str]:
    """argv with a job's weights named from the output folder (<out>/runs/<job>/weights/...): the folder may
    be another clone's or moved, or given as a relative path (the default experiments/), and its evaluations
    stay current. Older args.json files hold absolute paths and checkpoints/ (the full training state, of
    which weights/ holds the same weights): they are read through this as well."""
    return [_RUN_CHECKPOINT.sub(rf"checkpoint=<out>/runs/\1/{WEIGHTS}/\2", a) for a in argv]


def _stamp(out: Path, ev: Eval) -> dict:
    """What the cached result must match: the arguments, and the trained iteration of the source checkpoint."""
    iterations = None
    if ev.source is not None:
        r = load_result(run_dir(out, ev.source) / "result.json") or {}
        iterations = r.get("iterations")
    return {"argv": _portable(ev.argv), "source_iterations": iterations}


def eval_result(out: Path, ev: Eval) -> dict | None:
    """The evaluation's result.json when it is current, else None."""
    d = eval_dir(out, ev.label)
    recorded = load_result(d / "args.json")
    if recorded is None or {**recorded, "argv": _portable(recorded.get("argv", []))} != _stamp(out, ev):
        return None
    return load_result(d / "result.json")


class _Captured(io.StringIO):
    """The CLI's stderr, kept for its error lines; its progress lines (rollout.PROGRESS_LINE) and the line
    saying it resumed a stopped evaluation (partial.RESUMED) go on to `stream`, named by the evaluation."""

    def __init__(self, label: str, stream):
        from atc_torchrl.evaluation.partial import RESUMED  # (torch: imported when evaluations run)
        from atc_torchrl.evaluation.rollout import PROGRESS_LINE

        super().__init__()
        self.label, self.stream, self.progress_line, self.resumed = label, stream, PROGRESS_LINE, RESUMED

    def write(self, text: str) -> int:
        if self.progress_line.search(text.rstrip()) or self.resumed in text:
            self.stream.write(text.replace("] ", f"] eval {self.label}: ", 1))
            self.stream.flush()
        return super().write(text)


def _evaluate(ev: Eval, out: str) -> Outcome:
    """Run the evaluation CLI on ev.argv (its table and result line captured, its progress lines shown),
    record args.json."""
    from atc_torchrl.commands.evaluate import main

    d = eval_dir(Path(out), ev.label)
    stderr = sys.stderr
    buf = _Captured(ev.label, stderr)
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(buf):
            code = main([*ev.argv, f"out={d}", "progress=false"])
    finally:
        for h in logging.getLogger("atc_torchrl").handlers:  # the CLI binds its log to the stderr of the call
            if getattr(h, "stream", None) is buf:
                h.stream = stderr
    if code == 130:  # the CLI turned a Ctrl-C into its exit code: the command stops too, as in training
        raise KeyboardInterrupt
    errors = [line for line in buf.getvalue().splitlines() if line.startswith("error:")]
    result = load_result(d / "result.json")
    if code != 0 or errors or result is None:
        return Outcome(ev.name, False, errors[-1] if errors else f"exit code {code}; {ev.command()}")
    write_json(d / "args.json", _stamp(Path(out), ev))
    scores = ", ".join(f"{m} {result[m]['score_mean']:.3f} +- {result[m]['score_std']:.3f}" for m in result["modes"])
    return Outcome(ev.name, True, f"{result['episodes']} episodes: {scores}")


def run_evals(opts: Options, evals: list[Eval], ok: dict) -> dict[str, bool]:
    """Run the evaluations not yet current (each once) -> {name: done}, jobs' outcomes in `ok` included."""
    unique = {e.label: e for e in evals}
    todo = []
    for ev in unique.values():
        if eval_result(opts.out, ev) is not None:
            ok[ev.name] = True
        else:
            todo.append(ev)
    if todo:
        log.info("%d evaluations to run (%d current ones kept)", len(todo), len(unique) - len(todo))
    # one with workers= spreads its episodes over processes of its own (BlueSky): those run one at a time
    own = [e for e in todo if any(a.startswith("workers=") and a != "workers=1" for a in e.argv)]
    call = lambda e: (_evaluate, (e, str(opts.out)))  # noqa: E731
    execute([e for e in todo if e not in own], opts.jobs, call, lambda e: e.source, ok)
    return execute(own, 1, call, lambda e: e.source, ok)

