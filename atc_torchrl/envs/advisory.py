"""The advisory levers (docs/advisories.md): advisories a controller would accept. Each is opt-in; with all
three off (the defaults) nothing here runs and the environment is the paper's, bit for bit.

- env.reward.change_psi: a penalty on each manoeuvre's onset (physics.step_reward), beside psi on every
  non-hold step;
- env.advisory_min_interval_s: an aircraft whose advisory changed less than this ago keeps it (the policy's
  action for it is overridden);
- env.advisory = "clearance": an advisory is a target speed held until changed (decelerate / accelerate move
  the target env.advisory_step_kt, hold keeps it), flown to at the usual rates by either simulator.

The state keys (layout.ADVISORY_STATE): prev_action [E, M] the advisory each aircraft flew last step (HOLD
before its first: a slot holds one aircraft, so entry starts from the empty state's HOLD), advisory_lock
[E, M] the steps it is still kept, target_v [E, M] its target TAS (kt; 0 = none yet: its current speed).
When a lever is on they are observed as ("agents", key) too (play() counts manoeuvres from the advisories
flown), and as 3 ownship columns appended to ("agents", "observation") (`with_features`: the policy sees its
advisory state; the widths: features.widths(..., advisory=True)).
"""

from __future__ import annotations

import math

import torch
from torchrl.data import Categorical, Unbounded

from atc_torchrl.envs import features as F
from atc_torchrl.envs.layout import ADVISORY_STATE
from atc_torchrl.errors import ConfigError
from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD

ADVISORY_MODES = ("step", "clearance")  # env.advisory


def check_config(cfg) -> None:
    """EnvConfig's checks of the advisory fields (env.reward.change_psi: with the other reward terms)."""
    if cfg.advisory not in ADVISORY_MODES:
        raise ConfigError(f"env.advisory = {cfg.advisory!r}: choose one of {ADVISORY_MODES} (step: the paper's "
                          "per-step advisories; clearance: a target speed held until changed)")
    for name, zero in (("advisory_step_kt", False), ("advisory_min_interval_s", True)):
        v = getattr(cfg, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not (ok and (v >= 0 if zero else v > 0)):
            raise ConfigError(f"env.{name} = {v!r}: must be a {'non-negative' if zero else 'positive'} number of "
                              f"{'seconds (0: off)' if zero else 'kt (the clearance step, e.g. 20)'}")


def enabled(cfg) -> bool:
    """Any lever on: the advisory state is updated each step and observed."""
    return cfg.reward.change_psi > 0 or cfg.advisory_min_interval_s > 0 or cfg.advisory == "clearance"


def settings(cfg) -> str:
    """The levers of `cfg` in a message: "(env.advisory=clearance, ...)" or "(all off)"."""
    on = [f"env.advisory={cfg.advisory}"] if cfg.advisory != "step" else []
    on += [f"env.advisory_min_interval_s={cfg.advisory_min_interval_s:g}"] if cfg.advisory_min_interval_s > 0 else []
    on += [f"env.reward.change_psi={cfg.reward.change_psi:g}"] if cfg.reward.change_psi > 0 else []
    return f"({', '.join(on) or 'all off'})"


def lock_steps(cfg) -> int:
    """The steps after a change in which the advisory is kept: a change at step t may be followed by the next
    one at t + n only when n * step_s >= min_interval_s (so an interval <= step_s binds nothing)."""
    return max(math.ceil(cfg.advisory_min_interval_s / cfg.step_s - 1e-9) - 1, 0)


def advise(cfg, dynamics, st: dict, action, active):
    """The advisories flown this step -> (action [E, M], the advisory state after the step, target TAS [E, M]
    or None). Off: the policy's actions, nothing else. Tensor-only (inside the compiled step graph).

    Min interval, step mode: a locked aircraft keeps its previous advisory, and any change (a hold after a
    decelerate too) starts the lock. Clearance mode: a locked aircraft holds (its clearance stands) and each
    new clearance (a non-hold) starts the lock."""
    if not enabled(cfg):
        return action, {}, None
    prev, lock = st["prev_action"], st["advisory_lock"]
    clearance = cfg.advisory == "clearance"
    new = {}
    n = lock_steps(cfg)
    if n:
        locked = active & (lock > 0)
        action = torch.where(locked, torch.full_like(action, HOLD) if clearance else prev, action)
        change = active & ((action != HOLD) if clearance else (action != prev))
        new["advisory_lock"] = torch.where(change, n, (lock - active.long()).clamp(min=0))
    new["prev_action"] = torch.where(active, action, prev)
    target = None
    if clearance:
        target = clearance_target(action, st["target_v"], st["v"], cfg.advisory_step_kt, dynamics.tas_min,
                                  dynamics.tas_max)
        new["target_v"] = torch.where(active, target, st["target_v"])
    return action, new, target


def clearance_target(action, target_v, v, step_kt: float, lo: float, hi: float):
    """Each aircraft's target TAS after its advisory: decelerate / accelerate move the standing target (its
    current speed before the first clearance) step_kt down / up within the envelope [lo, hi]; hold keeps it."""
    base = torch.where(target_v > 0, target_v, v)
    sign = (action == ACCELERATE).to(v.dtype) - (action == DECELERATE).to(v.dtype)
    return (base + sign * step_kt).clamp(lo, hi)


def observed(cfg, st: dict) -> dict:
    """The observation's advisory keys (fresh tensors: the state may be written in place by a reset)."""
    return {k: st[k].clone() for k in ADVISORY_STATE} if enabled(cfg) else {}


def add_specs(cfg, specs: dict) -> None:
    """The advisory keys in the observation spec under "agents", when a lever is on."""
    if not enabled(cfg):
        return
    agents = specs["observation_spec"]["agents"]
    e, m = agents.shape
    dev = agents.device
    agents["prev_action"] = Categorical(3, shape=(e, m), device=dev)
    agents["advisory_lock"] = Unbounded((e, m), dtype=torch.int64, device=dev)
    agents["target_v"] = Unbounded((e, m), device=dev)


def features(prev_action, advisory_lock, target_v, v, n_lock: int, speed_span_kt: float):
    """The ownship columns of the advisory state [..., 3] (features.OWN_ADVICE, OWN_LOCK, OWN_TARGET_GAP): the
    advisory in force (-1 decelerate, 0 hold, +1 accelerate), the lock left (0 free .. 1 just changed: the
    next decision is overridden while > 0), the target's distance from the current TAS over the speed span (0
    before a clearance)."""
    dev = (prev_action - HOLD).to(v.dtype)
    left = advisory_lock.to(v.dtype) / max(n_lock, 1)
    gap = torch.where(target_v > 0, (target_v - v) / speed_span_kt, torch.zeros_like(v))
    return torch.stack((dev, left, gap), -1)


def with_features(cfg, own, st: dict, activef):
    """The ownship features `own` [E, M, F] with the advisory state's columns appended (zero where inactive),
    when a lever is on; else `own` itself (the graphs and values of the paper's observation are untouched)."""
    if not enabled(cfg):
        return own
    cols = features(st["prev_action"], st["advisory_lock"], st["target_v"], st["v"], lock_steps(cfg),
                    F.SPEED_MAX_KT - F.SPEED_MIN_KT)
    return torch.cat([own, cols * activef.unsqueeze(-1)], -1)
