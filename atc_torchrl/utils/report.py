"""The headline-figures contract: one JSON object in <run_dir>/result.json and as the last stdout line."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("atc_torchrl")


def setup_logging(level=logging.INFO):
    """Logs and banners go to stderr, so stdout's last line is the result JSON."""
    os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    if not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%H:%M:%S"))
        log.addHandler(h)
        log.setLevel(level)
        log.propagate = False
    return log


def _clean(x):
    """NaN / inf are not JSON: report them as null."""
    if isinstance(x, float) and (x != x or x in (float("inf"), float("-inf"))):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def emit_result(result: dict, run_dir: str | Path | None) -> dict:
    result = _clean(result)
    if run_dir is not None:
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        tmp = run_dir / "result.json.tmp"
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(run_dir / "result.json")
    sys.stderr.flush()
    print(json.dumps(result), flush=True)
    return result
