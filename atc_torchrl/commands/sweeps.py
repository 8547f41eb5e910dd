"""Hydra sweeps of train.py: job folder names that show the swept values, the launchers' per-job resources, and
the summary written when a sweep ends (commands/sweep_summary.py; docs/sweeps.md).

    python -m atc_torchrl sweeps summarize MULTIRUN_DIR   # (re)build the summary of a sweep, e.g. an interrupted one

conf/config.yaml lists SweepSummary in hydra.callbacks. Hydra instantiates it in the launching process before the
sweep starts, and pickles it (inside the launcher's context) into every remote job of the Slurm and Ray launchers;
importing this module registers the resolvers below, so they exist wherever a job's folder name is resolved.
"""

from __future__ import annotations

import hashlib
import sys
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, read_write

from atc_torchrl.commands.sweep_summary import parse_override, safe_name, short_value

NAME_MAX = 120  # characters of a job folder name (a file name may have 255 bytes)


def job_name(num: Any, overrides: Any, exclude: Any = ()) -> str:
    """`<num>_<key>=<value>,...` from a job's task overrides in command-line order, without those whose key
    matches a pattern of `exclude` (fnmatch: threads, logger.*); `<num>` alone when none is left."""
    items = []
    for text in overrides or ():
        key, value = parse_override(text)
        if any(fnmatchcase(key, str(p)) for p in exclude or ()):
            continue
        key = safe_name(key.replace("/", "."))
        items.append(f"no-{key}" if value is None else f"{key}={short_value(value)}")
    name = f"{num}_{','.join(items)}" if items else str(num)
    if len(name) > NAME_MAX:  # whole items up to the limit, then how many were left out and a hash of the whole
        digest = hashlib.sha1(name.encode()).hexdigest()[:8]
        kept, size = [], len(str(num)) + 16
        for item in items:
            if size + len(item) + 1 > NAME_MAX:
                break
            kept.append(item)
            size += len(item) + 1
        name = f"{num}_{','.join(kept + [f'+{len(items) - len(kept)}'])}_h{digest}"
    return name


def job_cpus(threads: Any, workers: Any) -> int:
    """CPU cores a training job uses: the learner's threads and one per collector worker process."""
    return int(threads) + int(workers or 0)


def job_gpus(device: Any) -> int:
    return 1 if str(device).startswith("cuda") else 0


def register_resolvers() -> None:
    for name, fn in (("atc.job_name", job_name), ("atc.cpus", job_cpus), ("atc.gpus", job_gpus)):
        OmegaConf.register_new_resolver(name, fn, replace=True)


register_resolvers()


def constant_keys(config: DictConfig) -> list[str]:
    """The keys a sweep's command line sets to one value for all its jobs (`env.aircraft=4` beside
    `algo.lr=1e-4,3e-4`); none when nothing is swept (then the names show every override)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    overrides = OverridesParser.create().parse_overrides(list(config.hydra.overrides.task))
    params = OmegaConf.select(config, "hydra.sweeper.params", default=None) or {}  # a sweeper's search space
    swept = {o.key_or_group for o in overrides if o.is_sweep_override()} | set(params)
    return [o.key_or_group for o in overrides if o.key_or_group not in swept] if swept else []


class SweptNames(Callback):
    """Leaves the overrides a sweep holds constant out of its job folder names, so they show the swept values.

    Every job's config is composed anew from the sweep's hydra overrides plus the job's own (Hydra's
    load_sweep_config, in the launching process or a remote job); so the constant keys are added to
    hydra.job.config.override_dirname.exclude_keys as one more hydra override, recorded in multirun.yaml.
    """

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        od = config.hydra.job.config.override_dirname
        keys = list(od.exclude_keys) + [k for k in constant_keys(config) if k not in od.exclude_keys]
        if len(keys) == len(od.exclude_keys):
            return
        quoted = ",".join(f"'{k}'" for k in keys)  # quoted: a pattern's * and a group's / as they are
        with read_write(config.hydra):
            config.hydra.overrides.hydra.append(f"hydra.job.config.override_dirname.exclude_keys=[{quoted}]")
            od.exclude_keys = keys


class SweepSummary(Callback):
    """Writes the sweep's summary (summary.csv, summary.md, learning_curves.png) into its sweep dir when the
    sweep ends. A sweep stopped before its end has none: `python -m atc_torchrl sweeps summarize DIR` builds it."""

    def __init__(self):
        self.sweep_dir: str | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        # Resolved now, before the sweeper: ${now:...} is cached in this config, so the jobs get the same dir
        self.sweep_dir = str(config.hydra.sweep.dir)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from atc_torchrl.errors import ConfigError
        from atc_torchrl.commands.sweep_summary import summarize

        sweep_dir = self.sweep_dir or str(config.hydra.sweep.dir)
        try:
            paths = summarize(sweep_dir)
        except ConfigError as exc:
            print(f"no sweep summary: {exc}", file=sys.stderr)
            return
        except Exception as exc:  # the jobs' own results stay; the summary can be rebuilt
            print(f"sweep summary failed ({type(exc).__name__}: {exc}); rebuild it with "
                  f"`python -m atc_torchrl sweeps summarize {sweep_dir}`", file=sys.stderr)
            return
        print("sweep summary: " + ", ".join(str(p) for p in paths), file=sys.stderr)


USAGE = "usage: python -m atc_torchrl sweeps summarize MULTIRUN_DIR"


def main(argv: list[str] | None = None) -> int:
    from atc_torchrl.commands.app import fail
    from atc_torchrl.errors import ConfigError

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["-h"], ["--help"]):
        print(f"{USAGE}\n\n{__doc__}")
        return 0
    if len(argv) != 2 or argv[0] != "summarize":
        fail(f"expected `summarize MULTIRUN_DIR`, got {' '.join(argv) or 'nothing'} ({USAGE})")
    from atc_torchrl.commands.sweep_summary import summarize

    try:
        paths = summarize(Path(argv[1]))
    except ConfigError as exc:
        fail(str(exc))
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
