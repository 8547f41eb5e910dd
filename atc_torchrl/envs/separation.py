"""Pairwise separation: closest approach of every pair of aircraft within one decision interval.

Within a 12 s step each aircraft flies (nearly) straight at (nearly) constant speed, so its motion is taken as
linear between its start and end positions; the closest approach of two linear motions has a closed form.
This catches a loss of separation between two decision instants, which instant checks miss.
(An aircraft turning at a polyline waypoint within the step cuts that corner by well under 0.1 nm.)

Hot-path functions take and return float masks (1.0 = True): compiled CPU kernels vectorise float loads and
stores but not bool ones (measured: a bool [1024, 30, 30] output costs ~30x a float one).
"""

from __future__ import annotations

import torch

FAR = 1e9  # "no such pair": a finite stand-in for +inf, so that masks can multiply without NaN


def pair_valid(active: torch.Tensor) -> torch.Tensor:
    """[E, M, M] float, 1 where both slots are active and distinct; `active` is a float [E, M] mask."""
    m = active.shape[-1]
    off_diag = 1.0 - torch.eye(m, dtype=active.dtype, device=active.device)
    return active.unsqueeze(-1) * active.unsqueeze(-2) * off_diag


def closest_approach(p0: torch.Tensor, p1: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Minimum distance (nm) of every pair over the step, [E, M, M]; FAR where the pair is not valid."""
    d0 = p0.unsqueeze(-2) - p0.unsqueeze(-3)  # [E, M, M, 2]: ownship minus intruder at the start
    dd = (p1.unsqueeze(-2) - p1.unsqueeze(-3)) - d0  # change of the relative position over the step
    den = (dd * dd).sum(-1)
    t = (-(d0 * dd).sum(-1) / den.clamp(min=1e-12)).clamp(0.0, 1.0)
    dmin = (d0 + t.unsqueeze(-1) * dd).norm(dim=-1)
    return torch.where(pair_valid(active) > 0, dmin, FAR)


def separation_reward(d: torch.Tensor, los_nm: float, alpha: float, delta: float, radius_nm: float):
    """R(s): -1 in LOS, -alpha + delta * d / radius within the radius, 0 beyond (d may be FAR)."""
    shaped = -alpha + delta * d / radius_nm
    return torch.where(d < los_nm, -1.0, torch.where(d < radius_nm, shaped, torch.zeros_like(d)))
