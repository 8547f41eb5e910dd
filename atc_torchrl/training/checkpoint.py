"""Checkpoints: atomic writes, weights_only loads, one clear error for a corrupt or mismatched file.

Everything is stored as tensors, numbers and strings so that torch.load(weights_only=True) accepts it: the
config as YAML text, RNG states as uint8 tensors, the simulator state as a dict of tensors.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from atc_torchrl.errors import ConfigError

FORMAT = "atc-torchrl-checkpoint/1"


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write to a temporary file and rename: a crash mid-write never leaves a truncated checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"checkpoint {path}: no such file; give the path of a .pt file in a run's checkpoints/")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, or unsafe content
        raise ConfigError(
            f"checkpoint {path}: cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); "
            "it is corrupt or not an atc-torchrl checkpoint: use another one (e.g. checkpoints/best.pt)"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfigError(f"checkpoint {path}: not an atc-torchrl checkpoint (expected format {FORMAT})")
    return payload


def load_model_weights(module: torch.nn.Module, state: dict, path) -> None:
    """Load network weights, turning a shape or key mismatch into an error that names the cause."""
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        first = [ln.strip() for ln in str(exc).splitlines() if ln.strip()][1:3]
        raise ConfigError(
            f"checkpoint {path}: its network does not match this model config ({'; '.join(first)[:300]}); "
            "use the same model (model=...) and widths as the run that wrote it"
        ) from None
