"""Pairwise separation: closest approach of every pair of aircraft within one decision interval.

Within a 12 s step each aircraft flies (nearly) straight at (nearly) constant speed, so its motion is taken as
linear between its start and end positions; the closest approach of two linear motions has a closed form.
This catches a loss of separation between two decision instants, which instant checks miss.
(An aircraft turning at a polyline waypoint within the step cuts that corner by well under 0.1 nm.)

Hot-path functions take and return float masks (1.0 = True): compiled CPU kernels vectorise float loads and
stores but not bool ones.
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


WIDTHS = (8, 12, 16, 20, 24)  # compacted widths (case A, E = 1024: at most 18 of 30 active; width 30 = all slots)


def active_width(active: torch.Tensor) -> int:
    """The width to compact `active` [E, M] to: the smallest of WIDTHS that holds the most active slots of
    any episode, or M (no compaction). Few distinct values: a compiled graph is specialised to each."""
    m = active.shape[-1]
    n = int(active.sum(-1).max()) if active.numel() else 0
    return next((w for w in WIDTHS if n <= w < m), m)


def compact(active: torch.Tensor, w: int):
    """The active slots of each episode, in slot order, as columns 0..n-1 of [E, w]: (slot of each column,
    valid column, column of each slot [E, M] with w for an inactive one).

    Everything pairwise involves active aircraft only (the rest is masked), and an episode has few of them
    at a time (case A, 1024 episodes: at most 18 of 30): pairwise work on [E, w, w] instead of [E, M, M].
    Slot order is kept, so the slot-order selection over the compacted columns selects the same intruders.
    Columns past an episode's count are not valid (slot 0 stands in for them: read, never written back).
    """
    e, m = active.shape
    col = torch.where(active, active.to(torch.long).cumsum(-1) - 1, w)  # inactive slots: a spare column w
    slots = torch.arange(m, device=active.device).expand(e, m)
    index = torch.zeros(e, w + 1, dtype=torch.long, device=active.device).scatter_(1, col, slots)[:, :w]
    valid = torch.arange(w, device=active.device) < active.sum(-1, keepdim=True)
    return index * valid, valid, col


def expand_rows(values: torch.Tensor, index: torch.Tensor, valid: torch.Tensor, m: int, fill=0.0):
    """[E, w, ...] rows at compacted columns -> [E, M, ...] rows at their slots, `fill` elsewhere (a scatter
    into a spare row for the invalid columns, rather than a gather of every output row)."""
    e, w = index.shape
    rows = torch.where(valid, index + m * torch.arange(e, device=index.device).unsqueeze(-1), e * m)  # spare: e*m
    out = torch.full((e * m + 1, *values.shape[2:]), fill, dtype=values.dtype, device=values.device)
    out = out.index_put((rows.reshape(-1),), values.reshape(e * w, *values.shape[2:]))
    return out[: e * m].view(e, m, *values.shape[2:])


def separation_compact(p0, p1, active, los_pairs, los_nm: float, w: int):
    """closest_approach over the active aircraft only (`compact`, width w): each aircraft's closest distance to
    any other over the step [E, M] (FAR without one) and the distinct LOS pairs so far [E, M, M]. The same
    values as on all pairs: a pair with an inactive aircraft is never closer than FAR nor a new LOS pair."""
    e, m = active.shape
    cols, valid, _ = compact(active, w)
    p0_c = p0.gather(1, cols.unsqueeze(-1).expand(e, w, 2))
    p1_c = p1.gather(1, cols.unsqueeze(-1).expand(e, w, 2))
    dpair = closest_approach(p0_c, p1_c, valid.to(p0.dtype))  # [E, w, w]
    d_close = expand_rows(dpair.amin(-1), cols, valid, m, fill=FAR)
    under = (dpair < los_nm).to(dpair.dtype).triu(1)
    # the compacted pairs (i, j) -> flat index of (slot i, slot j) in los_pairs; pairs with an invalid column
    # go to a spare entry (they are never under: FAR)
    pair_ok = valid.unsqueeze(-1) & valid.unsqueeze(-2)
    flat = (cols.unsqueeze(-1) * m + cols.unsqueeze(-2)) + (m * m) * torch.arange(e, device=p0.device).view(e, 1, 1)
    flat = torch.where(pair_ok, flat, e * m * m).reshape(-1)
    old = los_pairs.reshape(-1)
    new = torch.maximum(old.gather(0, flat.clamp(max=e * m * m - 1)), under.reshape(-1))
    out = torch.cat([old, old.new_zeros(1)]).index_put((flat,), new)
    return d_close, out[: e * m * m].view(e, m, m)
