"""The rules every generated sector keeps, checked on the sector as loaded (layout_problems) and, route by
route, while the generator builds it (the same helpers): lengths, crossing angles, clearance from route
starts and ends, spacing of crossings along a route, and lateral clearance of legs that do not meet."""

from __future__ import annotations

import numpy as np

from .sector import Sector

LENGTH_NM = (100.0, 300.0)
ANGLE_DEG = (10.0, 170.0)
START_CLEAR_NM = 20.0  # no crossing or merge nearer a route's start ...
END_CLEAR_NM = 10.0  # ... or its end
CROSS_GAP_NM = 10.0  # distinct crossings on one route at least this far apart
LATERAL_NM = 8.0  # legs that do not meet stay this far apart (opposing parallels included)


def real_legs(xy):
    """(starts, ends) [L, 2] of the real legs of xy: its collinear vertices (where others join) left out."""
    d = np.diff(xy, axis=0)
    turn = np.abs(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]) > 1e-6 * np.linalg.norm(d[:-1], axis=1) * \
        np.linalg.norm(d[1:], axis=1)
    v = xy[np.concatenate([[True], turn, [True]])]
    return v[:-1], v[1:]


def _point_seg(p, s0, v):
    w = p - s0
    t = np.clip((w[..., 0] * v[..., 0] + w[..., 1] * v[..., 1]) / np.maximum(v[..., 0] ** 2 + v[..., 1] ** 2, 1e-12),
                0.0, 1.0)
    return np.hypot(w[..., 0] - t * v[..., 0], w[..., 1] - t * v[..., 1])


def seg_dist(p0, p1, q0, q1):
    """[N, M] distances between segments p0-p1 [N, 2] and q0-q1 [M, 2] (0 where they cross)."""
    a0, a1, b0, b1 = p0[:, None], p1[:, None], q0[None], q1[None]
    va, vb = a1 - a0, b1 - b0
    d = np.minimum(np.minimum(_point_seg(a0, b0, vb), _point_seg(a1, b0, vb)),
                   np.minimum(_point_seg(b0, a0, va), _point_seg(b1, a0, va)))

    def side(o, v, r):  # which side of the line o + t v point r is on
        return np.sign(v[..., 0] * (r[..., 1] - o[..., 1]) - v[..., 1] * (r[..., 0] - o[..., 0]))

    meet = (side(a0, va, b0) * side(a0, va, b1) < 0) & (side(b0, vb, a0) * side(b0, vb, a1) < 0)
    return np.where(meet, 0.0, d)


def crossing_problem(s_a, s_b, len_a, len_b, angle):
    if not ANGLE_DEG[0] <= angle <= ANGLE_DEG[1]:
        return f"crossing at {angle:.1f} deg"
    if min(s_a, s_b) < START_CLEAR_NM or s_a > len_a - END_CLEAR_NM or s_b > len_b - END_CLEAR_NM:
        return "crossing near a route's start or end"
    return None


def gap_problem(s_list):
    s = sorted(s_list)  # crossings with several routes at one place count once
    return any(1e-6 < b - a < CROSS_GAP_NM for a, b in zip(s, s[1:]))


def layout_problems(sector: Sector) -> list[str]:
    """Every rule of the generator that `sector` breaks (lengths, crossings, spacing, near legs): [] if none."""
    out, lengths, xys = [], sector.route_length, sector.waypoints_xy
    out += [f"route {r}: {ln:.1f} nm long" for r, ln in enumerate(lengths) if not LENGTH_NM[0] <= ln <= LENGTH_NM[1]]
    on_route = [[] for _ in xys]
    for c in sector.crossings:
        problem = crossing_problem(c.s_a, c.s_b, lengths[c.route_a], lengths[c.route_b], c.angle_deg)
        if problem:
            out.append(f"routes {c.route_a} and {c.route_b}: {problem}")
        on_route[c.route_a].append(c.s_a)
        on_route[c.route_b].append(c.s_b)
    out += [f"route {r}: crossings under {CROSS_GAP_NM:g} nm apart" for r, s in enumerate(on_route) if gap_problem(s)]
    p0, p1, owner = stack_all(xys)
    d = seg_dist(p0, p1, p0, p1)  # every real leg against every other, one call
    near = (d > 1e-6) & (d < LATERAL_NM) & (owner[:, None] < owner[None, :])
    out += [f"routes {a} and {b}: legs {d[i, j]:.1f} nm apart" for i, j in zip(*np.nonzero(near))
            for a, b in [(owner[i], owner[j])]]
    starts = np.array([xy[0] for xy in xys])
    ds = seg_dist(starts, starts, p0, p1)  # [R, N]: each start against every leg
    other = ~(starts[:, None] == starts[owner][None]).all(-1)  # not a route of its own stream (nor itself)
    out += [f"route {r} starts {ds[r, i]:.1f} nm from route {owner[i]}"
            for r, i in zip(*np.nonzero(other & (ds < LATERAL_NM)))]
    return out


def stack_all(xys):
    legs = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int))
    for r, xy in enumerate(xys):
        legs = stack_legs(legs, xy, r)
    return legs


def stack_legs(legs, xy, r):
    """legs (starts, ends, route index) with route r's real legs added."""
    a, b = real_legs(xy)
    return np.concatenate([legs[0], a]), np.concatenate([legs[1], b]), np.concatenate([legs[2], np.full(len(a), r)])
