"""What every command shares: composition, the preflight checks, one-line errors and one mapping of
exceptions to exit codes.

Hydra reports a bad override (a wrong type, an unknown key, a missing group option) in several lines and
exits 1, and only after it has created the run directory. So a command first composes its config with the
same overrides through Hydra's compose API (a fraction of a second), validates it with its schema and checks
that its output folder can be written; only then does the work (or Hydra's job) run. Sweeps (-m) and
Hydra's own flags (--help, --cfg, ...) go straight to Hydra: each sweep job validates its own config.

Exit codes (`exit_code`): 0 done, 2 bad input (ConfigError), 1 a failure while working (WorkerFailure,
TrainingDiverged, WriteError, OSError), 128 + signal number when interrupted (Interrupted), 130 on a second
Ctrl-C (KeyboardInterrupt).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Callable

from atc_torchrl.errors import ConfigError, Interrupted, TrainingDiverged, WorkerFailure, WriteError

log = logging.getLogger("atc_torchrl")
ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"  # the repository's Hydra configs: train.py's, and conf/commands/ for the other commands


def fail(message: str, code: int = 2):
    """One `error:` line on stderr, then exit."""
    sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()
    sys.exit(code)


def exit_code(exc: BaseException, interrupted: str) -> int | None:
    """The exit code of `exc`, after writing its one line (`interrupted`: what a second Ctrl-C leaves);
    None for an exception that is no failure of the command (a bug: let its traceback show)."""
    if isinstance(exc, ConfigError):  # bad input: one clear line, no traceback
        message, code = f"error: {exc}", 2
    elif isinstance(exc, (WorkerFailure, TrainingDiverged, WriteError)):  # the message names the cause, what is kept
        message, code = f"error: {exc}", 1
    elif isinstance(exc, Interrupted):
        message, code = str(exc), 128 + exc.signum
    elif isinstance(exc, OSError):  # a log or result write failed (disk full, read-only)
        message, code = f"error: cannot write {exc.filename or 'an output'}: {exc.strerror or exc}", 1
    elif isinstance(exc, KeyboardInterrupt):  # a second Ctrl-C: stop now
        message, code = f"interrupted: {interrupted}", 130
    else:
        return None
    sys.stderr.write(message + "\n")
    sys.stderr.flush()
    return code


def guarded(work: Callable[[], object], interrupted: str) -> int:
    """Run `work()`: 0, or the exit code of what it raised (`exit_code`)."""
    try:
        work()
    except (Exception, KeyboardInterrupt) as exc:
        code = exit_code(exc, interrupted)
        if code is None:
            raise
        return code
    return 0


def compose_error(exc: Exception) -> str:
    """Hydra's composition errors as one line: what Hydra says, then the cause's first line."""
    parts = [str(exc).strip().splitlines()[0].rstrip(".") if str(exc).strip() else type(exc).__name__]
    cause = exc.__cause__
    if cause is not None and str(cause).strip():
        first = str(cause).strip().splitlines()[0]
        if first not in parts[0]:
            parts.append(first)
    return ": ".join(parts)


def compose_config(argv: list[str], config_name: str, config_dir: str | Path | None = None,
                   return_hydra_config: bool = False):
    """The config of `argv` (Hydra overrides) on `config_name`: a YAML of `config_dir`, or a ConfigStore node.
    Hydra's errors propagate (`compose_error` makes them one line)."""
    from hydra import compose, initialize, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with (initialize_config_dir(config_dir=str(config_dir), version_base="1.3") if config_dir
              else initialize(config_path=None, version_base="1.3")):
            return compose(config_name, overrides=argv, return_hydra_config=return_hydra_config)
    finally:
        GlobalHydra.instance().clear()


def preflight(config_dir: str | None, config_name: str, overrides: list[str], validate: Callable, run_dir_key: str):
    """Compose, validate and check the run directory; a problem is one `error:` line and exit 2."""
    from omegaconf import OmegaConf, open_dict

    try:
        cfg = compose_config(overrides, config_name, config_dir, return_hydra_config=True)
    except Exception as exc:  # Hydra's override, composition and missing-config errors
        fail(compose_error(exc))
    run_dir = OmegaConf.select(cfg, run_dir_key, default=None)
    with open_dict(cfg):
        del cfg["hydra"]
    try:
        validate(cfg)
    except ConfigError as exc:
        fail(str(exc))
    if run_dir:
        check_writable(Path(str(run_dir)), "the run directory (hydra.run.dir)")


def check_writable(path: Path, what: str):
    """The nearest existing folder of `path` must be writable: otherwise one line names the fix."""
    probe = path.resolve()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        fail(f"{what} {path} cannot be created: {probe} is not a writable folder; choose another one "
             f"(e.g. hydra.run.dir=/tmp/run)")


def run_app(task: Callable, config_dir: str | None, config_name: str, validate: Callable,
            run_dir_key: str = "hydra.run.dir"):
    """Preflight (single runs), then Hydra runs `task(cfg)` as its job."""
    import hydra

    argv = sys.argv[1:]
    if not any(a.startswith("-") for a in argv):
        preflight(config_dir, config_name, argv, validate, run_dir_key)
    hydra.main(config_path=config_dir, config_name=config_name, version_base="1.3")(task)()


def make_out_dir(path: Path, flag: str = "out") -> Path:
    """Create an output folder the user named, before any work: a folder that cannot be created or written
    is bad input (one line naming `flag=`), so an hour of episodes is never lost to it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the output folder {path}: {exc.strerror or exc}; give {flag}=<a "
                          "writable folder>") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write to the output folder {path}: permission denied; give {flag}=<a writable "
                          "folder>")
    return path


def set_path(d: dict, path: str, value):
    """d["a"]["b"] = value for path "a.b" (the nested dicts created where missing)."""
    *parents, last = path.split(".")
    for p in parents:
        d = d.setdefault(p, {})
    d[last] = value


def env_overrides(overrides: list[str], cfg) -> dict:
    """The env fields given on the command line (env.a.b=...), with their composed (typed) values."""
    from omegaconf import OmegaConf

    out, env = {}, None
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0]
        if key.startswith("env."):
            env = OmegaConf.to_container(cfg, resolve=True)["env"] if env is None else env
            value = env
            for part in key[4:].split("."):
                value = value[part]
            out[key[4:]] = value
    return out


def setup_command_logging():
    """The package's log on the stderr of now (an earlier setup may have bound another one); torchrl quiet."""
    from atc_torchrl.utils.report import setup_logging

    setup_logging()
    for h in log.handlers:
        if type(h) is logging.StreamHandler:
            h.stream = sys.stderr  # not setStream: it flushes the old stream, which may be closed
    logging.getLogger("torchrl").setLevel(logging.WARNING)


def run_command(argv: list[str], doc: str, schema, where: str, compose_fn, task, sweep=None,
                interrupted: str = "rerun the same command to go on") -> int:
    """The frame of a key=value command: --help prints `doc` and the schema's fields (declared at `where`); logs
    go to stderr; `compose_fn(argv)` composes (Hydra's errors as one line), `task(cfg, argv)` runs, its
    exceptions become one line and an exit code (`exit_code`); `sweep(argv)` takes flags (-m, --cfg, ...)."""
    from omegaconf import OmegaConf

    if any(a in ("-h", "--help", "help") for a in argv):
        sys.stderr.write(doc + f"\nFields ({where}):\n" + OmegaConf.to_yaml(OmegaConf.structured(schema)))
        return 0
    setup_command_logging()
    if sweep is not None and any(a.startswith("-") for a in argv):
        sweep(argv)
        return 0
    try:
        cfg = compose_fn(argv)
    except Exception as exc:  # Hydra's override and composition errors, as one line
        sys.stderr.write(f"error: {compose_error(exc)}\n")
        return 2
    return guarded(lambda: task(cfg, argv), interrupted)
