"""How the routes of a sector relate: crossings, exactly shared stretches (merges, diverges), arrival streams,
and the near-collinear overlaps that are probably mistakes (SectorWarning).

A shared stretch is a common sub-polyline of two routes flown the same way: the same consecutive waypoints
(identical lat/lon). A merge is a stretch that starts inside both routes, a diverge one that starts at both
routes' first waypoint; routes with the same first waypoint are one arrival stream (aircraft enter once,
then take a branch). Legs that run nearly collinear without being identical, or that share a path flown the
other way, still warn: there a crossing point is ill-defined and the routes are not one path.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from atc_torchrl.errors import ConfigError

_EPS_T = 1e-9  # tolerance on segment parameters, so a crossing exactly at a vertex is not lost
_DEDUP_NM = 1e-6  # ... and the same vertex crossing found on two adjacent segments is kept once
_INSIDE_NM = 1e-6  # a crossing this far inside a shared stretch (at its own offset) is the stretch itself
# Two legs overlap where they are within _OVERLAP_DEG of parallel (either way) and closer than _OVERLAP_NM:
# there a crossing point is no single place (0.1 nm of lateral offset moves it > 1 nm along the routes)
# and aircraft on the two legs side by side are already in loss of separation (the 3 nm minimum).
_OVERLAP_NM = 3.0
_OVERLAP_DEG = 5.0
_OVERLAP_MIN_NM = 1.0  # shorter shared stretches are not reported


class SectorWarning(UserWarning):
    """A sector file that loads but is probably not what its author meant (e.g. two overlapping routes)."""


@dataclass(frozen=True)
class Shared:
    """The stretch routes route_a < route_b fly together, same way: route_a from s = a0 to a1 nm, route_b from
    b0 to b1 (same length; s_b = s_a + (b0 - a0) inside it). A merge has a0, b0 > 0; a diverge a0 = b0 = 0."""

    route_a: int
    route_b: int
    a0: float
    a1: float
    b0: float
    b1: float

    @property
    def length(self) -> float:
        return self.a1 - self.a0


# ---------------------------------------------------------------- crossings


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def polyline_crossings(pa, cum_a, pb, cum_b):
    """Every segment-segment intersection of polylines pa, pb: [(s_a, s_b, x, y, angle_deg)] sorted by s_a."""
    r, w = pa[1:] - pa[:-1], pb[1:] - pb[:-1]  # [Na, 2], [Nb, 2]
    qp = pb[None, :-1] - pa[:-1, None]  # [Na, Nb, 2]
    den = _cross2(r[:, None], w[None])
    par = np.abs(den) <= 1e-12 * np.linalg.norm(r, axis=1)[:, None] * np.linalg.norm(w, axis=1)[None]
    den = np.where(par, 1.0, den)
    t, u = _cross2(qp, w[None]) / den, _cross2(qp, r[:, None]) / den
    ok = ~par & (t >= -_EPS_T) & (t <= 1 + _EPS_T) & (u >= -_EPS_T) & (u <= 1 + _EPS_T)
    out = []
    for i, j in zip(*np.nonzero(ok)):
        ti, uj = float(np.clip(t[i, j], 0, 1)), float(np.clip(u[i, j], 0, 1))
        s_a = cum_a[i] + ti * (cum_a[i + 1] - cum_a[i])
        s_b = cum_b[j] + uj * (cum_b[j + 1] - cum_b[j])
        ang = math.degrees(math.atan2(abs(_cross2(r[i], w[j])), float(r[i] @ w[j])))
        dup = [k for k, o in enumerate(out) if abs(s_a - o[0]) < _DEDUP_NM and abs(s_b - o[1]) < _DEDUP_NM]
        if dup:  # one place where several legs meet (a vertex): keep the widest angle, the one the routes meet
            k = dup[0]  # at (at a merge or diverge the others are a shared leg against its own continuation)
            out[k] = (*out[k][:4], max(out[k][4], ang))
            continue
        x, y = pa[i] + ti * r[i]
        out.append((float(s_a), float(s_b), float(x), float(y), ang))
    return sorted(out)


def outside_shared(found, sh: Shared | None):
    """The crossings of `found` (polyline_crossings of the pair) that are not strictly inside its shared stretch:
    the merge and diverge points stay, the stretch's own interior vertices (legs meeting end to end) go."""
    if sh is None:
        return found
    off = sh.b0 - sh.a0
    return [c for c in found if not (sh.a0 + _INSIDE_NM < c[0] < sh.a1 - _INSIDE_NM
                                     and abs(c[1] - c[0] - off) < _INSIDE_NM)]


# ---------------------------------------------------------------- shared stretches and streams


def pair_shared(pa, cum_a, pb, cum_b, a=0, b=1):
    """(Shared or None, legs [Na, Nb] bool, count) for routes a < b given as exact vertex arrays (lat/lon, or
    the local frame): legs[i, j] where leg i of a is leg j of b, same way; count = separate stretches."""
    eq = (pa[:, None, :] == pb[None, :, :]).all(-1)  # [Pa, Pb]
    m = eq[:-1, :-1] & eq[1:, 1:]
    if not m.any():
        return None, m, 0
    # a stretch = a maximal diagonal run of shared legs; it starts where the leg before is not shared
    prev = np.zeros_like(m)
    prev[1:, 1:] = m[:-1, :-1]
    starts = np.argwhere(m & ~prev)
    i, j = (int(v) for v in starts[0])
    n = 0
    while i + n < m.shape[0] and j + n < m.shape[1] and m[i + n, j + n]:
        n += 1
    sh = Shared(a, b, float(cum_a[i]), float(cum_a[i + n]), float(cum_b[j]), float(cum_b[j + n]))
    return sh, m, len(starts)


def find_shared(source, names, lls, cums):
    """(shared, legs): one Shared per route pair with a common same-way sub-polyline, and {(a, b): [Na, Nb]
    bool} the legs it is made of. Identical routes are left out (they warn). ConfigError for two stretches."""
    shared, legs = [], {}
    for a in range(len(lls)):
        for b in range(a + 1, len(lls)):
            if np.array_equal(lls[a], lls[b]) or np.array_equal(lls[a], lls[b][::-1]):
                continue
            sh, m, count = pair_shared(lls[a], cums[a], lls[b], cums[b], a, b)
            if count > 1:
                raise ConfigError(
                    f"sector {source}: routes {names[a]!r} and {names[b]!r} share {count} separate stretches "
                    "of waypoints; two routes may share at most one (join once, split once): make them one route, "
                    "or move a waypoint so that they only cross")
            if sh is not None:
                shared.append(sh)
                legs[a, b] = m
    return shared, legs


def find_streams(lls):
    """Arrival streams: routes with the same first waypoint are one stream, in route order."""
    streams = []
    for r, ll in enumerate(lls):
        for st in streams:
            if np.array_equal(lls[st[0]][0], ll[0]):
                st.append(r)
                break
        else:
            streams.append([r])
    return streams


# ---------------------------------------------------------------- overlaps that warn


def _linear_range(f0, f1, lo, hi):
    """Elementwise [u_lo, u_hi] of the u where lo <= f0 + u (f1 - f0) <= hi (empty: u_lo >= u_hi)."""
    df = f1 - f0
    flat = np.abs(df) < 1e-12
    u1, u2 = (lo - f0) / np.where(flat, 1.0, df), (hi - f0) / np.where(flat, 1.0, df)
    inside = (f0 >= lo) & (f0 <= hi)
    return (np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(u1, u2)),
            np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(u1, u2)))


def polyline_overlaps(pa, cum_a, pb, cum_b, skip=None):
    """Stretches where a leg of pb runs within _OVERLAP_NM of a leg of pa and within _OVERLAP_DEG of parallel.

    Returns [(s_b0, s_b1, s_a0, s_a1, same_way)], one per overlapping leg pair: distances along each route
    from its start, nm (s_a0 > s_a1 where the routes run opposite ways). skip [Na, Nb]: leg pairs left out
    (the legs of an exactly shared stretch).
    """
    la, lb = np.diff(cum_a), np.diff(cum_b)  # [Na], [Nb] leg lengths, nm
    ra = (pa[1:] - pa[:-1]) / la[:, None]  # unit directions of pa's legs, and their left normals
    na = np.stack([-ra[:, 1], ra[:, 0]], axis=-1)
    cos = ra @ ((pb[1:] - pb[:-1]) / lb[:, None]).T  # [Na, Nb]
    q0, q1 = pb[None, :-1] - pa[:-1, None], pb[None, 1:] - pa[:-1, None]  # pb's leg ends from pa's leg start
    # [Na, Nb] each: pb's leg ends in the frame of pa's leg (along it from its start, and to its left), nm
    along0, along1 = np.einsum("ijk,ik->ij", q0, ra), np.einsum("ijk,ik->ij", q1, ra)
    side0, side1 = np.einsum("ijk,ik->ij", q0, na), np.einsum("ijk,ik->ij", q1, na)
    # u in [0, 1] along pb's leg: its point must project inside pa's leg and lie within the lateral band
    a_lo, a_hi = _linear_range(along0, along1, 0.0, la[:, None])
    h_lo, h_hi = _linear_range(side0, side1, -_OVERLAP_NM, _OVERLAP_NM)
    u_lo, u_hi = np.maximum(np.maximum(a_lo, h_lo), 0.0), np.minimum(np.minimum(a_hi, h_hi), 1.0)
    ok = (np.abs(cos) >= math.cos(math.radians(_OVERLAP_DEG))) & (u_hi > u_lo)
    if skip is not None:
        ok &= ~skip
    out = []
    for i, j in zip(*np.nonzero(ok)):
        u = np.array([u_lo[i, j], u_hi[i, j]])
        s_a = cum_a[i] + np.clip(along0[i, j] + u * (along1[i, j] - along0[i, j]), 0.0, la[i])
        s_b = cum_b[j] + u * lb[j]
        out.append((float(s_b[0]), float(s_b[1]), float(s_a[0]), float(s_a[1]), bool(cos[i, j] > 0)))
    return out


def warn_overlaps(source, names, lls, xys, cums, shared_legs):
    """SectorWarning for each pair of routes that are identical or run nearly collinear over a stretch (see
    _OVERLAP_NM) other than the legs they share exactly (shared_legs, from find_shared)."""
    fix = (f"merge them into one route, or separate them (at least {_OVERLAP_NM:g} nm apart, or crossing at more "
           f"than {_OVERLAP_DEG:g} deg)")
    for a in range(len(xys)):
        for b in range(a + 1, len(xys)):
            pair = f"sector {source}: routes {names[a]!r} and {names[b]!r}"
            same, reverse = np.array_equal(lls[a], lls[b]), np.array_equal(lls[a], lls[b][::-1])
            if same or reverse:
                how = "identical" if same else "the same path flown the other way"
                warnings.warn(f"{pair} are {how}: crossings between them are ill-defined; {fix}",
                              SectorWarning, stacklevel=4)  # 4: the caller of load_sector / Sector.from_dict
                continue
            found = sorted(polyline_overlaps(xys[a], cums[a], xys[b], cums[b], shared_legs.get((a, b))))
            if not found:
                continue
            shared, end = 0.0, -math.inf  # merged length along route b (adjacent legs may cover one stretch twice)
            for b0, b1, *_ in found:
                shared += max(0.0, b1 - max(b0, end))
                end = max(end, b1)
            if shared < _OVERLAP_MIN_NM:
                continue
            s_a = [s for f in found for s in f[2:4]]
            ways = {f[4] for f in found}
            way = "both ways" if len(ways) == 2 else "the same way" if True in ways else "opposite ways"
            warnings.warn(
                f"{pair} overlap for {shared:.1f} nm ({names[a]} from {min(s_a):.1f} to {max(s_a):.1f} nm and "
                f"{names[b]} from {found[0][0]:.1f} to {end:.1f} nm from their starts, flown {way}): nearly collinear, "
                f"within {_OVERLAP_DEG:g} deg and {_OVERLAP_NM:g} nm of each other, so their crossings are "
                f"ill-defined; {fix}; routes that share a path give it the same waypoints (a merge or diverge)",
                SectorWarning, stacklevel=4)
