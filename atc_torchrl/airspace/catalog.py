"""Case names: the built-in sectors A, B, C, the mix D, the generated sectors, and sector files.

`generated` is the training pool (seeds 0..63), `generated:N` the sector of seed N, `generated:N-M` the
pool of seeds N..M inclusive. Seeds >= HELD_OUT (100000) are the benchmark's: `generated` never reaches them.
"""

from __future__ import annotations

import os
import re
from importlib import resources
from pathlib import Path

import yaml

from atc_torchrl.errors import ConfigError

from .sector import Sector, _build, _fail

__all__ = ["HELD_OUT", "case_names", "generated_seeds", "load_sector", "resolve_case"]

_BUILTIN = ("A", "B", "C")
_MIXED = {"D": _BUILTIN}  # case D: one of A, B, C drawn uniformly per episode (done by the simulator)
GENERATED = "generated"
TRAIN_POOL = range(64)  # `generated`: the training pool of seeds 0..63
HELD_OUT = 100000  # seeds from here on are the benchmark's held-out sectors (no training or doc uses them)
MAX_POOL = 1024  # more sectors than this in one case is a typo (and minutes of building)
_SPEC = re.compile(r"(\d+)(?:-(\d+))?")
_SPEC_FIX = "give generated, generated:N or generated:N-M (seeds N..M inclusive, N <= M, non-negative integers)"


def case_names() -> list[str]:
    return [*_BUILTIN, *_MIXED, GENERATED]


def generated_seeds(name) -> list[int] | None:
    """The seeds a `generated...` case name stands for, None for any other name; ConfigError for a bad spec."""
    if not isinstance(name, str):
        return None
    text = name.strip()
    head, sep, spec = text.partition(":")
    if head.strip().lower() != GENERATED:
        return None
    if not sep:
        return list(TRAIN_POOL)
    m = _SPEC.fullmatch(spec.strip())
    if not m:
        raise ConfigError(f"case {text!r}: {spec.strip()!r} is not a seed or a seed range; {_SPEC_FIX}")
    lo = int(m.group(1))
    hi = int(m.group(2)) if m.group(2) is not None else lo
    if lo > hi:
        raise ConfigError(f"case {text!r}: the range starts after it ends ({lo} > {hi}); write generated:{hi}-{lo}")
    if hi - lo + 1 > MAX_POOL:
        raise ConfigError(f"case {text!r}: {hi - lo + 1} sectors; at most {MAX_POOL} in one case, give a shorter "
                          "range")
    return list(range(lo, hi + 1))


def _read_yaml(text, source):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        _fail(source, "file", f"not valid YAML{where}: {problem}")


def load_sector(name_or_path) -> Sector:
    """A built-in case ("A", "B", "C", any case), one generated sector ("generated:N") or a YAML sector file."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ConfigError(f"sector: got {name_or_path!r}; give a case name ({', '.join(_BUILTIN)}) or a YAML path")
    text = os.fspath(name_or_path)
    key = text.strip().upper()
    if isinstance(name_or_path, str) and key in _BUILTIN:
        res = resources.files(__package__).joinpath("cases").joinpath(f"{key}.yaml")
        return _build(_read_yaml(res.read_text(encoding="utf-8"), f"case {key}"), f"case {key}")
    if isinstance(name_or_path, str) and key in _MIXED:
        raise ConfigError(f"sector: case {key!r} is a per-episode mix of {', '.join(_MIXED[key])}, not one "
                          f"sector; use resolve_case({key!r})")
    seeds = generated_seeds(name_or_path)
    if seeds is not None:
        if len(seeds) != 1:
            raise ConfigError(f"sector: case {text!r} is a pool of {len(seeds)} generated sectors, not one; use "
                              f"resolve_case({text!r}), or generated:N for one")
        from .generator import generate_sector  # on first use: `python -m ...generator` then runs it fresh

        return generate_sector(seeds[0])
    path = Path(text).expanduser()
    looks_like_path = path.suffix.lower() in (".yaml", ".yml") or os.sep in text or "/" in text
    if not path.exists():
        if looks_like_path or not isinstance(name_or_path, str):
            raise ConfigError(f"sector file {text}: file not found")
        raise ConfigError(f"sector: unknown case {text!r}; available cases: {', '.join(case_names())} "
                          "(or generated:N, generated:N-M), or give a path to a YAML sector file")
    if not path.is_file():
        raise ConfigError(f"sector file {text}: is not a file; give a path to a YAML sector file")
    try:
        content = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"sector file {text}: cannot be read ({e})") from None
    return _build(_read_yaml(content, str(path)), str(path))


def resolve_case(name_or_path) -> list[Sector]:
    """The sectors an environment may draw from: [A, B, C] for case D, the pool of a generated case, else the
    one sector."""
    if isinstance(name_or_path, str) and name_or_path.strip().upper() in _MIXED:
        return [load_sector(n) for n in _MIXED[name_or_path.strip().upper()]]
    seeds = generated_seeds(name_or_path)
    if seeds is not None:
        from .generator import generate_sector

        return [generate_sector(s) for s in seeds]
    return [load_sector(name_or_path)]
