"""Procedural sectors: generate_sector(seed) -> Sector, deterministic per seed, valid by construction.

2 to 6 routes of 100 to 300 nm, 1 to 3 legs each, built route by route in a local nm frame around CENTER:
a first route through the middle, then routes that cross an existing one (10 to 170 deg), merge into it
(join and share its path to the end), diverge from it (share its start and first stretch: one arrival
stream), merge and diverge again (share a stretch in the middle), or fly it the other way 8 to 16 nm
to the side. Each added route is kept only if the layout stays valid (validity.layout_problems: no crossing or merge
within 20 nm of a route start, crossings at least 10 nm apart along each route, legs that do not meet at
least 8 nm apart); a layout that cannot be completed is drawn again, all from one numpy Generator(seed).
Seeds >= catalog.HELD_OUT (100000) are the benchmark's held-out sectors. sector_dict writes one as a file:

    python -m atc_torchrl.airspace.generator SEED [OUT.yaml]
"""

from __future__ import annotations

import functools
import math
import sys
import warnings

import numpy as np

from . import geo
from .sector import Sector
from .topology import SectorWarning, outside_shared, pair_shared, polyline_crossings
from .validity import (LATERAL_NM, LENGTH_NM, crossing_problem, gap_problem, layout_problems, real_legs,
                       seg_dist, stack_legs)

CENTER = (41.3, -92.5)  # a fixed centre in the built-in cases' region (Iowa)
_KINDS = ("cross", "merge", "diverge", "merge_diverge", "opposing")
_P_KIND = (0.40, 0.20, 0.15, 0.10, 0.15)
_ATTEMPTS = 100  # layouts drawn per seed before giving up (none needs more than a few)
_TRIES = 12  # draws per added route


# ---------------------------------------------------------------- polyline helpers (local frame, nm)


def _cdf(p):
    cdf = np.cumsum(np.asarray(p, float))
    return cdf / cdf[-1]


_KIND_CDF = _cdf(_P_KIND)
_LEGS_CDF = {n: _cdf([0.45, 0.35, 0.20][:n]) for n in (1, 2, 3)}


def _pick(rng, cdf):
    """rng.choice(len(cdf), p=...) drawn the way numpy draws it (one uniform), without its overhead."""
    return int(cdf.searchsorted(rng.random(), side="right"))


def _signs(rng, n=None):
    """rng.choice([-1.0, 1.0], n), the same draws, without its overhead."""
    return float(_PM[rng.integers(0, 2)]) if n is None else _PM[rng.integers(0, 2, n)]


_PM = np.array([-1.0, 1.0])


def _dir(deg):
    return np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])


def _heading(v):
    return math.degrees(math.atan2(v[1], v[0]))


def _cum(xy):
    d = xy[1:] - xy[:-1]
    out = np.zeros(len(xy))
    np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=out[1:])
    return out


def _at(xy, s):
    """(point, leg index, unit direction) at distance s along polyline xy."""
    cum = _cum(xy)
    k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(xy) - 2))
    d = (xy[k + 1] - xy[k]) / (cum[k + 1] - cum[k])
    return xy[k] + (s - cum[k]) * d, k, d


def _split(routes, h, s):
    """Routes with a vertex at distance s along route h, inserted in every route that flies that leg (so the
    routes sharing it still share it exactly); returns (routes, index of the vertex in route h) or None when s
    is within 2 nm of an existing vertex."""
    xy = routes[h]
    p, k, _ = _at(xy, s)
    if min(np.hypot(*(xy[k] - p)), np.hypot(*(xy[k + 1] - p))) < 2.0:
        return None
    u, v = xy[k], xy[k + 1]
    out = []
    for r in routes:
        legs = np.nonzero((r[:-1] == u).all(1) & (r[1:] == v).all(1))[0]
        out.append(np.insert(r, legs[0] + 1, p, axis=0) if len(legs) else r)
    return out, k + 1


def _legs_from(p, heading, lengths, turns):
    """Polyline from p: leg i has length lengths[i] and heading heading + sum(turns[:i])."""
    pts, h = [np.asarray(p, float)], heading
    for i, ln in enumerate(lengths):
        h += turns[i - 1] if i else 0.0
        pts.append(pts[-1] + ln * _dir(h))
    return np.array(pts)


def _leg_plan(rng, total, max_legs=3):
    """Leg lengths (each >= 30 nm) and turns (10 to 35 deg either way) for a route of `total` nm."""
    n = max(1, min(1 + _pick(rng, _LEGS_CDF[max_legs]), int(total // 40)))
    frac = rng.dirichlet(np.full(n, 3.0))
    lengths = 30.0 + frac * (total - 30.0 * n)
    turns = _signs(rng, n - 1) * rng.uniform(10.0, 35.0, n - 1)
    return lengths, turns


def _through(rng, x, heading):
    """A 1-3 leg route passing through point x with the given heading there."""
    total = rng.uniform(120.0, 280.0)
    lengths, turns = _leg_plan(rng, total)
    k = int(rng.integers(len(lengths)))  # the leg that passes through x
    poly = _legs_from((0.0, 0.0), 0.0, lengths, turns)
    cum = _cum(poly)
    s_x = cum[k] + rng.uniform(0.2, 0.8) * lengths[k]
    p, _, d = _at(poly, s_x)
    rot = math.radians(heading - _heading(d))
    m = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    return (poly - p) @ m.T + x


def _offset(xy, d):
    """Polyline at lateral distance d (left of travel, miter joins)."""
    dirs = np.diff(xy, axis=0)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    n = np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)
    nv = np.concatenate([n[:1], n[:-1] + n[1:], n[-1:]])
    scale = np.concatenate([[1.0], 1.0 + (n[:-1] * n[1:]).sum(1), [1.0]])
    nv[1:-1] /= scale[1:-1, None]
    return xy + d * nv


def _cut(xy, s0, s1):
    """The part of polyline xy from s0 to s1 (s0 < s1)."""
    cum = _cum(xy)
    inner = xy[(cum > s0) & (cum < s1)]
    return np.concatenate([[_at(xy, s0)[0]], inner, [_at(xy, s1)[0]]])


# ---------------------------------------------------------------- route builders and the layout


def _angle(rng, lo, hi):
    return _signs(rng) * float(rng.uniform(lo, hi))


def _new_route(rng, routes, kind):
    """(routes with vertices added, the new route) for one added route of `kind`, or None if it does not fit."""
    h = int(rng.integers(len(routes)))
    host = routes[h]
    length = _cum(host)[-1]
    if kind == "cross":
        p, _, d = _at(host, rng.uniform(0.25, 0.75) * length)
        band = int(rng.integers(3))  # shallow, square-ish or nearly head-on, so every sample has a spread
        rel = rng.uniform(*[(12.0, 35.0), (35.0, 145.0), (145.0, 168.0)][band])
        return routes, _through(rng, p, _heading(d) + _signs(rng) * rel)
    if kind == "opposing":
        d = _angle(rng, 8.0, 16.0)
        new = _offset(host, d)[::-1]
        full = _cum(new)[-1]
        t0, t1 = rng.uniform(0.0, 25.0, 2)
        if full - t0 - t1 < LENGTH_NM[0] + 1.0:
            t0 = t1 = 0.0
        return routes, _cut(new, t0, full - t1)
    if kind in ("merge", "merge_diverge"):
        s_m = rng.uniform(40.0, 0.7 * length)
        split = _split(routes, h, s_m)
        if split is None:
            return None
        routes, i_m = split
        host = routes[h]
        in_len = rng.uniform(40.0, 140.0)
        _, _, d = _at(host, s_m + 1e-6)
        start = host[i_m] - in_len * _dir(_heading(d) + _angle(rng, 15.0, 70.0))
        if kind == "merge":
            return routes, np.concatenate([[start], host[i_m:]])
        s_d = s_m + rng.uniform(30.0, 90.0)
        if s_d > length - 40.0:
            return None
        split = _split(routes, h, s_d)
        if split is None:
            return None
        routes, i_d = split
        host = routes[h]
        return routes, np.concatenate([[start], host[i_m:i_d + 1], _out(rng, host, s_d)])
    # diverge: the host's start and first stretch, then a branch of its own
    s_d = rng.uniform(30.0, min(0.6 * length, 120.0))
    split = _split(routes, h, s_d)
    if split is None:
        return None
    routes, i_d = split
    return routes, np.concatenate([routes[h][:i_d + 1], _out(rng, routes[h], s_d)])


def _out(rng, host, s):
    """The branch leaving host at distance s: 1 or 2 legs, 15 to 70 deg off the host's direction."""
    _, _, d = _at(host, s - 1e-6)
    total = rng.uniform(50.0, 180.0)
    lengths, turns = _leg_plan(rng, total, max_legs=2)
    return _legs_from(_at(host, s)[0], _heading(d) + _angle(rng, 15.0, 70.0), lengths, turns)[1:]


def _fits(routes, legs, on_route, new):
    """(crossing positions on each route, with the new route last) if adding route `new` to `routes` (already
    split where it joins) keeps the layout valid, else None; legs: the existing routes' real legs, stacked
    (starts, ends, route index)."""
    if not LENGTH_NM[0] <= _cum(new)[-1] <= LENGTH_NM[1]:
        return None
    (n0, n1), (p0, p1, owner) = real_legs(new), legs
    d = seg_dist(n0, n1, p0, p1)  # one call for every existing route: the generator's hot spot
    if ((d > 1e-6) & (d < LATERAL_NM)).any():
        return None
    starts = np.array([r[0] for r in routes])
    other = ~(starts == new[0]).all(1)  # routes of the new route's stream share its start; others stay clear
    if seg_dist(starts[other], starts[other], n0, n1).min(initial=np.inf) < LATERAL_NM:
        return None
    if (seg_dist(new[:1], new[:1], p0, p1)[0][other[owner]] < LATERAL_NM).any():
        return None
    touch = np.bincount(owner, weights=d.min(0) <= 1e-6, minlength=len(routes)) > 0  # others cannot cross it
    cum_new, s_new, s_old = _cum(new), [], []
    for r, xy in enumerate(routes):
        if not touch[r]:
            s_old.append(on_route[r])
            continue
        cum = _cum(xy)
        sh, _, count = pair_shared(xy, cum, new, cum_new)
        if count > 1:
            return None
        found = outside_shared(polyline_crossings(xy, cum, new, cum_new), sh)
        if any(crossing_problem(s_a, s_b, cum[-1], cum_new[-1], ang) for s_a, s_b, _, _, ang in found):
            return None
        s_old.append(on_route[r] + [c[0] for c in found])
        s_new += [c[1] for c in found]
    if gap_problem(s_new) or any(gap_problem(s) for s in s_old):
        return None
    return [*s_old, s_new]


def _first_route(rng):
    while True:
        xy = _through(rng, rng.uniform(-30.0, 30.0, 2), rng.uniform(-180.0, 180.0))
        if LENGTH_NM[0] <= _cum(xy)[-1] <= LENGTH_NM[1]:
            return xy


def _draw_layout(rng):
    """One layout of 2-6 routes, each kept only if it leaves the layout valid; None if a route would not fit."""
    n = int(rng.integers(2, 7))
    routes = [_first_route(rng)]
    legs, on_route = stack_legs((np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int)), routes[0], 0), [[]]
    while len(routes) < n:
        kind = _KINDS[_pick(rng, _KIND_CDF)]
        for _ in range(_TRIES):
            made = _new_route(rng, routes, kind)
            fit = made and _fits(made[0], legs, on_route, made[1])
            if fit:
                routes, on_route = [*made[0], made[1]], fit
                legs = stack_legs(legs, made[1], len(routes) - 1)  # a split adds a collinear vertex: legs stay
                break
        else:
            return None
    return routes


def _to_dict(seed, xys):
    routes = []
    for i, xy in enumerate(xys):
        lat, lon = geo.aeqd_inverse(xy[:, 0], xy[:, 1], CENTER)
        routes.append({"name": f"R{i}", "waypoints": [[float(a), float(o)] for a, o in zip(lat, lon)]})
    return {"name": f"gen-{seed}", "description": f"generated sector, seed {seed}", "flight_level": 250,
            "center": list(CENTER), "routes": routes}


@functools.lru_cache(maxsize=4096)  # commands build the same sectors again and again (one per env, per eval)
def generate_sector(seed: int) -> Sector:
    """The generated sector of `seed` (a non-negative integer); the same sector for the same seed."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"generate_sector: seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    for _ in range(_ATTEMPTS):
        xys = _draw_layout(rng)
        if xys is None:
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", SectorWarning)
            sec = Sector.from_dict(_to_dict(seed, xys), source=f"generated:{seed}")
        # the lat/lon round trip moves vertices by ~1e-9 nm: check the sector as loaded, not the draft
        if not caught and not layout_problems(sec):
            return sec
    raise RuntimeError(f"generate_sector: no valid layout for seed {seed} in {_ATTEMPTS} draws")


def sector_dict(sector: Sector) -> dict:
    """The sector as a YAML-ready sector file (yaml.safe_dump it; loading it gives the same sector)."""
    return {"name": sector.name, "description": sector.description, "flight_level": sector.flight_level,
            "center": [float(v) for v in sector.center],
            "routes": [{"name": n, "waypoints": [[float(a), float(o)] for a, o in ll]}
                       for n, ll in zip(sector.route_names, sector.waypoints_latlon)]}


def main(argv=None) -> int:
    import yaml

    argv = sys.argv[1:] if argv is None else list(argv)
    if not 1 <= len(argv) <= 2 or not argv[0].isdigit():
        sys.stderr.write("usage: python -m atc_torchrl.airspace.generator SEED [OUT.yaml]\n")
        return 2
    sec = generate_sector(int(argv[0]))
    print(sec.summary())
    if len(argv) == 2:
        with open(argv[1], "w", encoding="utf-8") as f:
            yaml.safe_dump(sector_dict(sec), f, sort_keys=False, default_flow_style=None)
        print(f"wrote {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
