"""Checkpoints: atomic writes of finite weights only, weights_only loads, one clear error for a bad file.

Everything is stored as tensors, numbers and strings so that torch.load(weights_only=True) accepts it: the
config as YAML text, RNG states as uint8 tensors, the simulator state as a dict of tensors. Both training
(writes, resumes) and evaluation (rebuilds the policy) read them through this module.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import yaml

from atc_torchrl.errors import ConfigError, WriteError

FORMAT = "atc-torchrl-checkpoint/1"
ACTOR_PREFIX = "actor_network_params."  # ClipPPOLoss's state dict: the actor's weights under this prefix


def non_finite(state: dict) -> list[str]:
    """Names of the floating-point tensors of a state dict that hold NaN or inf."""
    return [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write to a temporary file and rename: a crash mid-write never leaves a truncated checkpoint, and a
    failed write (disk full, read-only) leaves the previous file as it was and no partial file behind.
    Non-finite network weights are never written (a diverged update must not replace a good checkpoint)."""
    path = Path(path)
    bad = non_finite(payload.get("loss", {}))
    if bad:
        raise WriteError(f"not saving {path}: the network weights are not finite ({bad[0]}); the previous "
                         f"{path.name} is kept")
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": FORMAT, **payload}, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}; the previous {path.name} is kept "
                         "(free space, or run in a writable folder: hydra.run.dir=...)") from None
    except BaseException:  # e.g. a second Ctrl-C mid-write: no partial file either
        tmp.unlink(missing_ok=True)
        raise
    return path


# A weights-only file (a shipped policy, a finished job's weights/last.pt): the run's config, its network
# weights (`loss`: actor and critic, so that init_from= starts a run from it), counters and episode record;
# no optimiser, RNG streams or episodes in flight, so it evaluates and starts runs but cannot resume=.
WEIGHTS_ONLY = ("config", "loss", "counters", "tracker")


def weights_only(payload: dict, path) -> dict:
    """The weights-only part of a checkpoint written by training (the same tensors, not copies)."""
    missing = [k for k in WEIGHTS_ONLY if k not in payload]
    if missing:
        raise ConfigError(f"checkpoint {path}: lacks {', '.join(missing)}; give a checkpoint written by training")
    return {k: payload[k] for k in WEIGHTS_ONLY}


def same_weights(a: dict, b: dict) -> bool:
    """Whether two state dicts hold the same tensors bit for bit (names, dtypes, shapes and values)."""
    return a.keys() == b.keys() and all(
        torch.is_tensor(a[k]) and torch.is_tensor(b[k]) and a[k].dtype == b[k].dtype and torch.equal(a[k], b[k])
        for k in a)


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


def checkpoint_config(payload: dict, path) -> dict:
    """The run config a checkpoint was written with, as a plain dict."""
    try:
        cfg = yaml.safe_load(payload.get("config", ""))
    except yaml.YAMLError:
        cfg = None
    if not isinstance(cfg, dict) or not isinstance(cfg.get("env"), dict):
        raise ConfigError(f"checkpoint {path}: its config (YAML text) is missing or unreadable")
    return cfg


def load_model_weights(module: torch.nn.Module, state: dict, path) -> None:
    """Load network weights; a key or shape mismatch, or a non-finite weight, is one error naming it."""
    bad = non_finite(state)
    if bad:
        raise ConfigError(
            f"checkpoint {path}: its network weights are not finite ({bad[0]} holds NaN or inf), the mark of a "
            "diverged update; use another checkpoint (e.g. checkpoints/best.pt of that run)"
        )
    own = module.state_dict()
    missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or extra or shapes:
        fix = "use the same model (model=...) and widths as the run that wrote it"
        if shapes:
            k = shapes[0]
            what = f"{k} is {tuple(state[k].shape)} there, {tuple(own[k].shape)} here"
            if k.endswith(("own_encoder.0.weight", "int_encoder.0.weight")):  # the observation's widths
                from atc_torchrl.envs.features import FEATURE_SETS

                fix = ("it reads another observation: use the env.features and advisory levers of the run that "
                       f"wrote it (widths {', '.join(f'{n}: {o} / {i}' for n, (o, i) in FEATURE_SETS.items())}; "
                       "an advisory lever on: 3 ownship columns more)")
        else:
            what = f"missing {missing[:2]}" if missing else f"unexpected {extra[:2]}"
        raise ConfigError(f"checkpoint {path}: its network does not match this model config ({what}); {fix}")
    module.load_state_dict(state)


def actor_weights(state: dict, net: torch.nn.Module, path) -> dict:
    """The bare network's weights out of a ClipPPOLoss state dict.

    The actor's parameters sit under "actor_network_params." followed by the path of the network inside the
    actor (e.g. "module.0.module." for ProbabilisticActor -> TensorDictModule -> net, with one more level
    where the net is wrapped); that inner prefix is found from the network's own last parameter name, so
    any wrapping of the network inside the actor loads the same way."""
    actor = {k[len(ACTOR_PREFIX):]: v for k, v in state.items() if k.startswith(ACTOR_PREFIX)}
    if not actor:
        raise ConfigError(f"checkpoint {path}: its 'loss' state holds no actor weights ({ACTOR_PREFIX}*)")
    probe = next(reversed(net.state_dict()))  # e.g. "W2.weight"
    hits = sorted((k for k in actor if k == probe or k.endswith("." + probe)), key=len)
    if not hits:
        raise ConfigError(
            f"checkpoint {path}: its network does not match its model config (no {probe!r} among the actor's "
            "weights); it was written by another version of atc-torchrl"
        )
    prefix = hits[0][: len(hits[0]) - len(probe)]
    return {k[len(prefix):]: v for k, v in actor.items() if k.startswith(prefix)}


def network_from_checkpoint(payload: dict, path):
    """-> (the bare policy network with the checkpoint's weights, in eval mode; the run's TrainConfig)."""
    from atc_torchrl.config import to_train_config
    from atc_torchrl.models import make_net

    try:
        cfg = to_train_config(checkpoint_config(payload, path))
    except ConfigError as exc:
        raise ConfigError(f"checkpoint {path}: its config is not valid here ({exc})") from None
    net = make_net(cfg.model.name, **cfg.model.net_kwargs())
    state = payload.get("loss")
    if not isinstance(state, dict):
        raise ConfigError(f"checkpoint {path}: holds no network weights (no 'loss' state)")
    load_model_weights(net, actor_weights(state, net, path), path)
    return net.eval(), cfg
