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
    """Load network weights; a key or shape mismatch is one error that names the first differing tensor."""
    own = module.state_dict()
    missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or extra or shapes:
        if shapes:
            k = shapes[0]
            what = f"{k} is {tuple(state[k].shape)} there, {tuple(own[k].shape)} here"
        else:
            what = f"missing {missing[:2]}" if missing else f"unexpected {extra[:2]}"
        raise ConfigError(
            f"checkpoint {path}: its network does not match this model config ({what}); "
            "use the same model (model=...) and widths as the run that wrote it"
        )
    module.load_state_dict(state)
