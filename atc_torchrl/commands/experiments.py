"""One command per experiment of the paper (docs/experiments.md):

    python -m atc_torchrl experiments NAME [--budget tiny|full] [--out DIR] [--jobs 2] [--cases A,B,C]
                                           [--variants d2mav_a,...] [--seeds 0,1] [--psi-baselines 0] [--mvp]
                                           [--no-train | --report-only]
    python -m atc_torchrl experiments list [--budget ...] [--out DIR]      # each experiment, its budget, its progress
    python -m atc_torchrl experiments ship RUN_DIR_OR_CHECKPOINT policies/NAME.pt [--weights last|best]

NAME: an experiment of experiments/registry.py (performance, convergence, scaling, actions, transfer,
referee, benchmark: its budgets tiny|quick|full, docs/benchmark.md), or all (every one; each training job once). Each writes <out>/<name>/<name>.csv, <name>.md and PNG figures; rerunning the same command skips what
is done and resumes interrupted training from checkpoints/last.pt. Exit codes: 0 done, 1 some job or
evaluation failed (one line each; rerun to retry), 2 bad input, 130 interrupted (rerun to resume).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path

from atc_torchrl.commands.app import exit_code
from atc_torchrl.errors import Interrupted
from atc_torchrl.experiments import registry
from atc_torchrl.experiments.budgets import BUDGETS, CASES, QUICK_ONLY, VARIANTS, Options

NAMES = (*registry.EXPERIMENTS, *registry.COMMANDS)
INTERRUPTED = ("running training saved checkpoints/last.pt, a running BlueSky evaluation its finished episodes; "
               "rerun the same command to resume")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints the usage too)
        sys.stderr.write(f"error: {message} (python -m atc_torchrl experiments --help)\n")
        sys.exit(2)


def _parser() -> Parser:
    p = Parser(prog="python -m atc_torchrl experiments", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("name", choices=NAMES, metavar="NAME", help=", ".join(NAMES))
    p.add_argument("paths", nargs="*", help="ship: the run folder (or checkpoint) and the file to write")
    p.add_argument("--budget", choices=sorted(BUDGETS), default="full")
    p.add_argument("--out", default=None, help="output folder (default experiments/, tiny: experiments/tiny/)")
    p.add_argument("--jobs", type=int, default=2, help="processes at once (default 2)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of each training job (default: the usable cores / --jobs)")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated, of A, B, C")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of " + ", ".join(VARIANTS))
    p.add_argument("--seeds", default="0", help="comma-separated training seeds")
    p.add_argument("--psi-baselines", type=float, default=0.0,
                   help="speed-change penalty of the baselines (the paper's: 0, none)")
    p.add_argument("--mvp", action="store_true", help="performance: also fly BlueSky's MVP (speed only)")
    p.add_argument("--weights", choices=("last", "best"), default="last", help="ship: which checkpoint of a run")
    p.add_argument("--methods", default="", help="benchmark: only these methods, comma-separated (scripted policy "
                   "names, shipped policy file stems, mvp; default: all of the budget's)")
    only = p.add_mutually_exclusive_group()
    only.add_argument("--no-train", action="store_true",
                      help="train nothing: evaluate and report the jobs that are done (the others: how far they are)")
    only.add_argument("--report-only", action="store_true",
                      help="write the reports from what is done so far; train and evaluate nothing")
    return p


def _choices(p: Parser, flag: str, text: str, allowed) -> tuple:
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in allowed]
    if not items or bad or len(set(items)) != len(items):
        what = f"{bad[0]!r} is not one of {', '.join(allowed)}" if bad else "give distinct, comma-separated values"
        p.error(f"{flag} {text!r}: {what}")
    return items


def options(args, p: Parser) -> Options:
    if args.jobs < 1:
        p.error(f"--jobs {args.jobs}: must be at least 1")
    if args.threads is not None and args.threads < 1:
        p.error(f"--threads {args.threads}: must be at least 1")
    if not args.psi_baselines >= 0:
        p.error(f"--psi-baselines {args.psi_baselines}: must be a non-negative number")
    try:
        seeds = tuple(int(s) for s in args.seeds.split(","))
    except ValueError:
        p.error(f"--seeds {args.seeds!r}: give comma-separated non-negative integers, e.g. 0,1,2")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        p.error(f"--seeds {args.seeds!r}: give distinct non-negative integers")
    cases = _choices(p, "--cases", args.cases, CASES)
    variants = _choices(p, "--variants", args.variants, VARIANTS)
    if args.budget not in ("tiny", "full") and args.name not in QUICK_ONLY:
        p.error(f"--budget {args.budget}: the benchmark's budget only; {args.name} runs on tiny or full")
    out = Path(args.out or ("experiments/tiny" if args.budget == "tiny" else "experiments"))
    argv = [f"--budget {args.budget}", f"--out {out}", f"--jobs {args.jobs}", f"--cases {','.join(cases)}",
            f"--variants {','.join(variants)}", f"--seeds {','.join(map(str, seeds))}"]
    argv += [f"--psi-baselines {args.psi_baselines:g}"] * (args.psi_baselines != 0) + ["--mvp"] * args.mvp
    return Options(BUDGETS[args.budget], out, args.jobs, args.threads or job_threads(args.jobs), cases, variants, seeds,
                   args.psi_baselines, args.mvp, not args.no_train, not args.report_only, tuple(argv),
                   tuple(x.strip() for x in args.methods.split(",") if x.strip()))


def job_threads(jobs: int) -> int:
    """Torch threads per training job: the cores this process may use, shared among `jobs` (one job on a
    2-core machine gets both; two get one each, as before)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // jobs)


def main(argv=None) -> int:
    from atc_torchrl.utils.report import setup_logging

    p = _parser()
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.name == "ship":
        if len(args.paths) != 2:
            p.error("ship takes two paths: the run folder (or a checkpoint .pt) and the file to write, e.g. "
                    "policies/d2mav_a_case_A.pt")
    elif args.paths:
        p.error(f"unexpected argument {args.paths[0]!r} after {args.name}")
    setup_logging()
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    signal.signal(signal.SIGTERM, _terminated)  # as Ctrl-C: running training saves last.pt (train() does it here)
    try:
        if args.name == "ship":
            from atc_torchrl.experiments.ship import ship

            print(ship(Path(args.paths[0]), Path(args.paths[1]), args.weights))
            return 0
        opts = options(args, p)
        from atc_torchrl.experiments import runner

        if args.name == "list":
            print(runner.status(opts))
            return 0
        if args.name == "benchmark":  # its own loop: a progress line after each round of evaluations
            from atc_torchrl.experiments import benchmark

            return benchmark.run(opts)
        names = list(registry.ALL) if args.name == "all" else [args.name]
        return runner.run(names, opts)
    except Interrupted as exc:  # SIGTERM, or a job's: the line says what every running job kept
        sys.stderr.write(f"interrupted: {INTERRUPTED}\n")
        return 128 + exc.signum
    except (Exception, KeyboardInterrupt) as exc:
        code = exit_code(exc, INTERRUPTED)
        if code is None:
            raise
        return code


def _terminated(signum, frame):
    raise Interrupted(signum, "terminated")


if __name__ == "__main__":
    sys.exit(main())
