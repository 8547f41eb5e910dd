"""The benchmark (issue 27, docs/benchmark.md): every method on held-out generated sectors and on the paper's
A, B, C, at 1x, 2x and 3x traffic, scored on the same fresh episodes; a table per density with each
method's gap to the oracle, and figures.

    python -m atc_torchrl experiments benchmark [--budget tiny|quick|full] [--jobs 2] [--out experiments]

A task is one `python -m atc_torchrl evaluate` of one method on one sector (a cell) at one traffic, with
num_envs = its episodes: every environment plays its first episode, which the env seed alone fixes, so every
method plays the same episodes (paired). With `pooled`, the held-out sectors are one environment instead
(case generated:N-M, each sector's metrics read from the summary's per_sector): on a CPU each sector alone
is faster (a pool steps every environment until its longest sector's episode ends; docs/benchmark.md). Its
result.json (written atomically by the CLI) and args.json are kept in
<out>/evals/benchmark/<method>/<sector>_<traffic>x/: a rerun skips the tasks that are current, and one whose
result does not read back whole is played again (never reported).
"""

from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import atc_torchrl
from atc_torchrl.experiments.budgets import Options
from atc_torchrl.experiments.evals import BLUESKY_WORKERS, Eval, bluesky_installed, eval_dir, eval_result
from atc_torchrl.experiments.pool import Outcome

log = logging.getLogger("atc_torchrl")

NAME = "benchmark"
TITLE = "Benchmark: held-out generated sectors and the paper's, 1x to 3x traffic, every method beside the oracle"
POLICIES = Path(atc_torchrl.__file__).resolve().parents[1] / "policies"  # the shipped policy files
SEED = 0  # every task's seed=: the same eval stream (episodes) for every method, checkpoints included


@dataclass(frozen=True)
class Bench:
    """One budget of the benchmark (as data, like budgets.py's)."""

    name: str
    heldout: tuple  # (first, last) seed of the held-out generated sectors (>= 100000: training never draws them)
    paper: tuple  # the paper's sectors (of --cases)
    traffic: tuple  # env.traffic of the cells (multiples of the paper's arrival rate)
    episodes: int  # fresh episodes per sector and cell (pooled: S sectors play S x episodes, drawn per episode)
    aircraft: int = 30
    scripted: tuple | None = None  # scripted policies (None: every one but those BlueSky flies, registry order)
    policies: bool | tuple = True  # every shipped policy file in policies/ (or these stems), greedy and sampled
    mvp_heldout: tuple = ()  # held-out seeds BlueSky's MVP flies (in BlueSky, ~11 s an episode: a subset)
    mvp_paper: tuple = ()  # paper sectors it flies
    mvp_episodes: int = 0  # per sector and cell
    eval: tuple = ("env.compile=false",)  # extra arguments of every vector task (compile: docs/benchmark.md)
    mvp_eval: tuple = ()  # extra arguments of the BlueSky tasks
    pooled: bool = False  # the held-out sectors as one environment (faster where a step is cheap: a GPU)
    home: str = NAME  # <out>/evals/<home>/... and <out>/<home>/: the full budget's own, so that it never replays
    # (and overwrites) the quick budget's cells, whose arguments differ, nor mixes budgets in one report

    def describe(self, paper: tuple) -> str:
        a, b = self.heldout
        mvp = (f"; BlueSky's MVP on {', '.join([*map('gen-{}'.format, self.mvp_heldout), *self.mvp_paper])}, "
               f"{self.mvp_episodes} episodes each" if self.mvp_episodes else "; no BlueSky")
        return (f"budget {self.name}: {b - a + 1} held-out generated sectors (seeds {a}-{b})"
                + (f" and {', '.join(paper)}" if paper else "")
                + f" at traffic {', '.join(f'{x:g}x' for x in self.traffic)}, {self.aircraft} aircraft an episode, "
                f"{self.episodes} fresh episodes per sector and cell"
                + (" (on average: the held-out sectors are one pool, drawn per episode), " if self.pooled else ", ")
                + f"the same episodes for every method{mvp}" + self._policies())

    def _policies(self) -> str:
        if self.policies is True:
            return ""
        return f"; shipped policies: {', '.join(self.policies)}" if self.policies else "; no shipped policies"


BENCH = {
    # the test suite's: end to end in seconds; its numbers mean nothing
    "tiny": Bench("tiny", (100000, 100001), ("A",), (2,), 2, aircraft=4, scripted=("hold", "rules", "oracle"),
                  policies=False, pooled=True),
    # a first look on this 2-core CPU in about an hour: the generalist (case D) and the case-C D2MAV-A only
    "quick": Bench("quick", (100000, 100019), ("A", "B", "C"), (1, 2, 3), 20, mvp_heldout=(100000,),
                   mvp_paper=("C",), mvp_episodes=10,
                   policies=("d2mav_a_case_D_seed0", "d2mav_a_case_C_seed0", "d2mav_a_generalist_clear_s0",
                             "d2mav_a_generalist_kick_s0")),
    "full": Bench("full", (100000, 100019), ("A", "B", "C"), (1, 2, 3), 200, mvp_heldout=(100000, 100001),
                  mvp_paper=("C",), mvp_episodes=20, home="benchmark_full"),
}


@dataclass(frozen=True)
class Method:
    name: str  # its folder: a scripted policy's name or a policy file's stem
    argv: tuple  # policy=NAME, or checkpoint=PATH mode=both
    modes: tuple  # the summaries its result holds: ("scripted",) or ("greedy", "sampled")
    bluesky: bool = False  # flown by BlueSky (on the MVP subset of cells)


@dataclass(frozen=True)
class Pool:
    tag: str  # a sector (gen-100000, A, ...) or heldout (the pooled held-out sectors)
    case: str  # env.case
    group: str  # "held-out" or "paper": the tables' two halves


@dataclass(frozen=True)
class Task:
    method: Method
    pool: Pool
    traffic: float
    episodes: int  # in all, over the pool's sectors
    ev: Eval
    sectors: tuple  # the sector names, in per_sector's order


def bench(opts: Options) -> Bench:
    return BENCH[opts.budget.name]


def paper_cases(opts: Options) -> tuple:
    return tuple(c for c in bench(opts).paper if c in opts.cases)


@functools.lru_cache(maxsize=None)
def sector_names(case: str) -> tuple | None:
    """The sectors of a case in per_sector's order, or None where the case cannot be loaded (the generated
    sectors before airspace/generator.py existed)."""
    from atc_torchrl.airspace import resolve_case
    from atc_torchrl.errors import ConfigError

    try:
        return tuple(s.name for s in resolve_case(case))
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        log.info("benchmark: case %s skipped: %s", case, exc)
        return None


def _policy_path(path: Path) -> str:
    """policies/NAME.pt from the repository root (the default): args.json stays current in another clone."""
    rel = os.path.relpath(path)
    return rel if not rel.startswith("..") else str(path)


def methods(opts: Options) -> list[Method]:
    """The scripted policies, then every shipped policy, then BlueSky's MVP (where BlueSky is installed)."""
    from atc_torchrl.models.registry import SCRIPTED

    b = bench(opts)
    names = [n for n, p in SCRIPTED.items() if p.simulator != "bluesky" and (b.scripted is None or n in b.scripted)]
    out = [Method(n, (f"policy={n}",), ("scripted",)) for n in names]
    if b.policies:
        out += [Method(f.stem, (f"checkpoint={_policy_path(f)}", "mode=both"), ("greedy", "sampled"))
                for f in sorted(POLICIES.glob("*.pt")) if b.policies is True or f.stem in b.policies]
    if b.mvp_episodes and "mvp" in SCRIPTED:
        if bluesky_installed():
            out.append(Method("mvp", ("policy=mvp", "simulator=bluesky", *BLUESKY_WORKERS), ("scripted",), True))
        else:
            log.info("benchmark: mvp skipped: BlueSky is not installed (pip install -e \".[bluesky]\")")
    return out


def pools(opts: Options, bluesky: bool = False) -> list[Pool]:
    """Each held-out sector (pooled: one environment of them all) and each paper sector; for BlueSky, the
    MVP subset, each sector alone (one episode stream each)."""
    b = bench(opts)
    if bluesky:
        seeds, cases = b.mvp_heldout, tuple(c for c in b.mvp_paper if c in opts.cases)
    else:
        seeds, cases = range(b.heldout[0], b.heldout[1] + 1), paper_cases(opts)
    out = []
    if b.pooled and not bluesky and len(seeds) > 1:
        out.append(Pool("heldout", f"generated:{min(seeds)}-{max(seeds)}", "held-out"))
    else:
        out += [Pool(f"gen-{s}", f"generated:{s}", "held-out") for s in seeds]
    out += [Pool(c, c, "paper") for c in cases]
    return [p for p in out if sector_names(p.case) is not None]


def tasks(opts: Options, chosen: bool = False) -> list[Task]:
    """Every (method, sector or pool, traffic), cheapest first: scripted, policies, BlueSky; chosen: only the
    methods of --methods (what a run plays; the report reads every method's)."""
    from atc_torchrl.errors import ConfigError

    b = bench(opts)
    ms = methods(opts)
    unknown = sorted(set(opts.methods) - {m.name for m in ms})
    if unknown:
        raise ConfigError(f"--methods: {', '.join(unknown)} not in this budget's methods ({', '.join(m.name for m in ms)})")
    out = []
    for m in ms:
        if chosen and opts.methods and m.name not in opts.methods:
            continue
        per_sector = b.mvp_episodes if m.bluesky else b.episodes
        for pool in pools(opts, m.bluesky):
            n = per_sector * len(sector_names(pool.case))
            envs = () if m.bluesky else (f"num_envs={n}",)  # every environment plays its first episode
            extra = b.mvp_eval if m.bluesky else b.eval
            for x in b.traffic:
                argv = (*m.argv, f"case={pool.case}", f"aircraft={b.aircraft}", f"episodes={n}", *envs,
                        f"seed={SEED}", f"env.traffic={x:g}", *extra)
                label = f"{b.home}/{m.name}/{pool.tag}_{x:g}x"
                out.append(Task(m, pool, x, n, Eval(label, argv), sector_names(pool.case)))
    return out


def complete(result, task: Task) -> bool:
    """Whether a task's result.json holds what the report reads: its case and episodes, a score per mode, and
    per_sector naming every sector of a pool."""
    names = task.sectors
    if not isinstance(result, dict) or result.get("case") != task.pool.case:
        return False
    if list(result.get("modes") or []) != list(task.method.modes):
        return False
    for mode in task.method.modes:
        s = result.get(mode)
        if not isinstance(s, dict) or s.get("episodes") != task.episodes:
            return False
        if not isinstance(s.get("score_mean"), (int, float)):
            return False
        if len(names) > 1 and set((s.get("per_sector") or {})) != set(names):
            return False
    return True


def results(opts: Options, ts: list[Task] | None = None) -> dict:
    """{task label: its result} of the tasks that are current and complete."""
    out = {}
    for t in ts if ts is not None else tasks(opts):
        r = eval_result(opts.out, t.ev)
        if r is not None and complete(r, t):
            out[t.ev.label] = r
    return out


def _replay_incomplete(opts: Options, ts: list[Task]):
    """A task whose result.json does not read back whole (hand-edited, cut short by a full disk) is played
    again, with a line: an unreadable one is not current anyway; a readable but incomplete one loses its
    args.json, so that eval_result no longer takes it as current."""
    from atc_torchrl.experiments.jobs import load_result

    for t in ts:
        d = eval_dir(opts.out, t.ev.label)
        if not (d / "result.json").is_file():
            continue
        r = eval_result(opts.out, t.ev)
        if r is not None and not complete(r, t):
            (d / "args.json").unlink()
        elif r is not None or load_result(d / "result.json") is not None:
            continue  # complete, or stale (other arguments): replayed without a word
        log.info("benchmark: %s: its result.json is unreadable or incomplete; it is played again", d)


def jobs(opts: Options) -> list:
    return []  # nothing to train: the benchmark plays shipped policies and scripted ones


def evals(opts: Options) -> list[Eval]:
    ts = tasks(opts)
    _replay_incomplete(opts, ts)
    return [t.ev for t in ts]


def budget_text(opts: Options) -> str:
    ts = tasks(opts)
    ms = {t.method.name for t in ts}
    return f"{len(ts)} evaluations ({len(ms)} methods); {bench(opts).describe(paper_cases(opts))}"


@dataclass(frozen=True)
class Share:
    """One worker's share of the tasks (every --jobs-th one, so that each gets cheap and dear ones alike)."""

    name: str
    evs: tuple


def _play_share(share: Share, out: str) -> Outcome:
    """A worker's tasks one after another in its process (a process per task would import torch again for
    each, about 5 s: as long as a cheap task), a line after each: how many, the time, an estimate of the rest."""
    from atc_torchrl.experiments.evals import _evaluate

    failed, t0 = [], time.monotonic()
    for i, ev in enumerate(share.evs, 1):
        o = _evaluate(ev, out)
        if not o.ok:
            failed.append(ev.label)
        spent = time.monotonic() - t0
        log.info("benchmark: %s: %s: %s: %s (%d / %d, %.0f s, about %.0f s to go)", share.name, ev.label,
                 "done" if o.ok else "failed", o.line, i, len(share.evs), spent, spent / i * (len(share.evs) - i))
    line = f"{len(share.evs) - len(failed)} of {len(share.evs)} evaluations done"
    return Outcome(share.name, not failed, line + (f"; failed: {', '.join(failed)}" if failed else ""))


def run(opts: Options) -> int:
    """The command: the tasks not yet done, in --jobs worker processes (--jobs 1: this one), then the report.
    -> 0, or 1 when some task failed (its line said why; rerun to retry)."""
    from atc_torchrl.experiments.pool import execute

    evs = [t.ev for t in tasks(opts, chosen=True)]
    _replay_incomplete(opts, tasks(opts, chosen=True))
    missing = [ev for ev in evs if eval_result(opts.out, ev) is None]
    todo = missing if opts.run else []  # --report-only plays nothing
    log.info("benchmark: %d evaluations, %d done, %d to run; %s; outputs in %s", len(evs), len(evs) - len(missing),
             len(todo), bench(opts).describe(paper_cases(opts)), opts.out)
    workers = max(1, min(opts.jobs, len(todo)))
    shares = [Share(f"worker {k + 1}/{workers}", tuple(todo[k::workers])) for k in range(workers)] if todo else []
    if workers > 1:
        os.environ["TQDM_DISABLE"] = "1"
    ok = execute(shares, workers, lambda s: (_play_share, (s, str(opts.out))), lambda s: None, {})
    path = report(opts)
    log.info("benchmark: wrote %s", path)
    return 0 if all(ok.values()) else 1


def report(opts: Options) -> Path:
    from atc_torchrl.experiments.benchmark_report import write_report

    ts = tasks(opts)
    b = bench(opts)
    return write_report(opts, TITLE, b.describe(paper_cases(opts)), b.traffic, b.aircraft, ts, results(opts, ts),
                        home=b.home)
