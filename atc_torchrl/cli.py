"""Command-line entry points as Hydra apps, with bad input as one `error:` line (exit 2) before any work.

Hydra reports a bad override (a wrong type, an unknown key, a missing group option) in several lines and
exits 1, and only after it has created the run directory. So an app first composes its config with the
same overrides through Hydra's compose API (a fraction of a second), validates it with its schema and checks
that the run directory can be written; only then does Hydra run the job. Sweeps (-m) and Hydra's own flags
(--help, --cfg, ...) go straight to Hydra: each sweep job validates its own config when it starts.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable

from atc_torchrl.errors import ConfigError


def fail(message: str, code: int = 2):
    sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()
    sys.exit(code)


def compose_error(exc: Exception) -> str:
    """Hydra's composition errors as one line: what Hydra says, then the cause's first line."""
    parts = [str(exc).strip().splitlines()[0].rstrip(".") if str(exc).strip() else type(exc).__name__]
    cause = exc.__cause__
    if cause is not None and str(cause).strip():
        first = str(cause).strip().splitlines()[0]
        if first not in parts[0]:
            parts.append(first)
    return ": ".join(parts)


def preflight(config_dir: str | None, config_name: str, overrides: list[str], validate: Callable, run_dir_key: str):
    """Compose, validate and check the run directory; a problem is one `error:` line and exit 2."""
    from hydra import compose, initialize, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf, open_dict

    GlobalHydra.instance().clear()
    init = (initialize_config_dir(config_dir=config_dir, version_base="1.3") if config_dir
            else initialize(config_path=None, version_base="1.3"))
    try:
        with init:
            cfg = compose(config_name, overrides=overrides, return_hydra_config=True)
    except Exception as exc:  # Hydra's override, composition and missing-config errors
        fail(compose_error(exc))
    finally:
        GlobalHydra.instance().clear()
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
