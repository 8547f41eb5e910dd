"""Sector = named routes (lat/lon polylines) projected once into a local AEQD frame, with their crossings,
the stretches they share and their arrival streams.

Sector files are YAML (see cases/A.yaml):

    name: A                       # optional, default: the file name
    description: ...              # optional
    flight_level: 250             # optional, default 250
    center: [lat, lon]            # optional, default: centre of the lat/lon bounding box of all waypoints
    routes:
      - {name: R0, waypoints: [[lat, lon], [lat, lon], ...]}   # >= 2 points, degrees; name default R<i>

Routes are flown as straight lines between waypoints in the local frame (x east, y north, nm), so lengths and
crossings are computed there. Routes that give the same consecutive waypoints share that stretch (a merge, or a
diverge where they also share their first waypoint: one arrival stream); see topology.py. Other collinear
overlaps have no single crossing point and are not reported as crossings; loading warns (SectorWarning) about
routes that are identical or run nearly collinear, closer than the separation minimum, over a stretch.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from atc_torchrl.errors import ConfigError

from . import geo
from .topology import (SectorWarning, Shared, find_shared, find_streams, outside_shared, polyline_crossings,
                       warn_overlaps)

__all__ = ["Crossing", "Sector", "SectorWarning", "Shared"]
_TOP_KEYS = ("name", "description", "flight_level", "center", "routes")
_ROUTE_KEYS = ("name", "waypoints")


@dataclass(frozen=True)
class Crossing:
    """One intersection of routes route_a < route_b (indices within the sector)."""

    route_a: int
    route_b: int
    s_a: float  # distance along route_a from its start, nm
    s_b: float  # distance along route_b from its start, nm
    x: float  # local frame, nm
    y: float
    lat: float  # degrees
    lon: float
    angle_deg: float  # angle between the two directions of travel: 0 same way, 90 square, 180 head-on


@dataclass(frozen=True, eq=False)  # eq=False: numpy fields make == ambiguous; identity is enough
class Sector:
    name: str
    route_names: list[str]
    num_routes: int
    center: tuple[float, float]
    waypoints_latlon: list[np.ndarray]  # [P_r, 2] (lat, lon) degrees
    waypoints_xy: list[np.ndarray]  # [P_r, 2] (x east, y north) nm
    cum_dist: list[np.ndarray]  # [P_r] distance along the route at each waypoint, nm
    route_length: np.ndarray  # [R] nm
    crossings: list[Crossing]
    description: str = ""
    flight_level: float = 250.0
    source: str = "<dict>"
    shared: list[Shared] = field(default_factory=list)  # exactly shared same-way stretches, one per route pair
    streams: list[list[int]] = field(default_factory=list)  # arrival streams (routes sharing their start)

    def __post_init__(self):
        if not self.streams:  # a Sector built by hand: every route its own stream
            object.__setattr__(self, "streams", [[r] for r in range(self.num_routes)])

    @classmethod
    def from_dict(cls, d, source: str = "<dict>") -> "Sector":
        return _build(d, source)

    def crossings_between(self, a: int, b: int) -> list[Crossing]:
        """Crossings of routes a and b (either order), sorted along route a."""
        lo, hi = min(a, b), max(a, b)
        found = [c for c in self.crossings if (c.route_a, c.route_b) == (lo, hi)]
        return sorted(found, key=lambda c: c.s_a if a == lo else c.s_b)

    def summary(self) -> str:
        """A few lines: routes and lengths, crossings and angles, shared stretches, arrival streams."""
        n = self.route_names
        lines = [f"{self.name}: {self.num_routes} routes, {len(self.crossings)} crossings, {len(self.shared)} "
                 f"shared stretches, {len(self.streams)} arrival streams {[[n[r] for r in st] for st in self.streams]}"]
        lines += [f"  {name}: {ln:.1f} nm, {len(xy) - 1} legs" for name, ln, xy in
                  zip(n, self.route_length, self.waypoints_xy)]
        lines += [f"  crossing {n[c.route_a]} x {n[c.route_b]}: {c.angle_deg:.0f} deg at {c.s_a:.1f} / {c.s_b:.1f} nm"
                  for c in self.crossings]
        lines += [f"  {'diverge' if sh.a0 == sh.b0 == 0 else 'merge'} {n[sh.route_a]} + {n[sh.route_b]}: "
                  f"{sh.length:.1f} nm shared ({sh.a0:.1f}-{sh.a1:.1f} / {sh.b0:.1f}-{sh.b1:.1f} nm)"
                  for sh in self.shared]
        return "\n".join(lines)

    def shared_between(self, a: int, b: int) -> Shared | None:
        """The stretch routes a and b share (route_a < route_b as stored), or None."""
        lo, hi = min(a, b), max(a, b)
        return next((sh for sh in self.shared if (sh.route_a, sh.route_b) == (lo, hi)), None)


# ---------------------------------------------------------------- validation


def _fail(source, field, problem):
    raise ConfigError(f"sector {source}: {field}: {problem}")


def _is_number(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _parse_point(v, source, field):
    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(_is_number(c) for c in v):
        _fail(source, field, f"got {v!r}; a point must be two numbers [lat, lon] in degrees")
    lat, lon = float(v[0]), float(v[1])
    if not (math.isfinite(lat) and math.isfinite(lon)):
        _fail(source, field, f"got {v!r}; lat and lon must be finite numbers")
    if not -90.0 <= lat <= 90.0:
        _fail(source, field, f"latitude {lat} is outside [-90, 90] (points are [lat, lon] in degrees)")
    if not -180.0 <= lon <= 180.0:
        _fail(source, field, f"longitude {lon} is outside [-180, 180] (points are [lat, lon] in degrees)")
    return lat, lon


def _check_keys(d, allowed, source, field):
    unknown = [k for k in d if k not in allowed]
    if unknown:
        _fail(source, field, f"unknown key {unknown[0]!r}; allowed keys: {', '.join(allowed)}")


def _parse_routes(d, source):
    routes = d.get("routes")
    if not isinstance(routes, list) or not routes:
        _fail(source, "routes", f"got {routes!r}; give a non-empty list of {{name, waypoints: [[lat, lon], ...]}}")
    names, points = [], []
    for i, r in enumerate(routes):
        field = f"routes[{i}]"
        if not isinstance(r, dict):
            _fail(source, field, f"got {r!r}; a route is a mapping {{name: ..., waypoints: [[lat, lon], ...]}}")
        _check_keys(r, _ROUTE_KEYS, source, field)
        name = r.get("name", f"R{i}")
        if not isinstance(name, str) or not name.strip():
            _fail(source, f"{field}.name", f"got {name!r}; a route name must be a non-empty string (quote it)")
        if name in names:
            _fail(source, f"{field}.name", f"duplicate route name {name!r} (also routes[{names.index(name)}])")
        wps = r.get("waypoints")
        if not isinstance(wps, list) or len(wps) < 2:
            _fail(source, f"{field}.waypoints", f"got {wps!r}; a route needs a list of at least 2 [lat, lon] points")
        pts = [_parse_point(p, source, f"{field}.waypoints[{j}]") for j, p in enumerate(wps)]
        for j in range(1, len(pts)):
            if pts[j] == pts[j - 1]:
                _fail(source, f"{field}.waypoints[{j}]", f"{list(pts[j])} repeats the previous point "
                      "(zero-length segment); consecutive waypoints must differ")
        names.append(name)
        points.append(np.array(pts, dtype=np.float64))
    return names, points


def _parse_center(d, points, source):
    if "center" in d:
        return _parse_point(d["center"], source, "center")
    allp = np.concatenate(points)
    (lat_lo, lon_lo), (lat_hi, lon_hi) = allp.min(0), allp.max(0)
    if lon_hi - lon_lo > 180.0:  # a bounding-box centre would land on the wrong side of the globe
        _fail(source, "center", "routes span more than 180 deg of longitude (antimeridian?); "
              "give center: [lat, lon] explicitly")
    return float(0.5 * (lat_lo + lat_hi)), float(0.5 * (lon_lo + lon_hi))


def _build(d, source):
    if not isinstance(d, dict):
        _fail(source, "file", f"top level is {type(d).__name__}; expected a mapping with keys {', '.join(_TOP_KEYS)}")
    _check_keys(d, _TOP_KEYS, source, "top level")
    default_name = "custom" if source.startswith("<") else Path(source).stem
    name = d.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        _fail(source, "name", f"got {name!r}; a sector name must be a non-empty string")
    desc = d.get("description", "")
    if not isinstance(desc, str):
        _fail(source, "description", f"got {desc!r}; must be a string")
    fl = d.get("flight_level", 250)
    if not _is_number(fl) or not math.isfinite(fl) or fl <= 0:
        _fail(source, "flight_level", f"got {fl!r}; must be a positive number (e.g. 250)")
    names, lls = _parse_routes(d, source)
    center = _parse_center(d, lls, source)

    xys, cums = [], []
    for i, ll in enumerate(lls):
        xy = geo.aeqd_forward(ll[:, 0], ll[:, 1], center)
        seg = np.hypot(*(xy[1:] - xy[:-1]).T)
        if seg.min() < 1e-6:  # distinct lat/lon can still be one point (e.g. at a pole)
            j = int(seg.argmin()) + 1
            _fail(source, f"routes[{i}].waypoints[{j}]", "same place as the previous point (zero-length segment)")
        xys.append(xy)
        cums.append(np.concatenate([[0.0], np.cumsum(seg)]))

    shared, shared_legs = find_shared(source, names, lls, cums)
    warn_overlaps(source, names, lls, xys, cums, shared_legs)
    by_pair = {(sh.route_a, sh.route_b): sh for sh in shared}
    crossings = []
    for a in range(len(xys)):
        for b in range(a + 1, len(xys)):
            found = outside_shared(polyline_crossings(xys[a], cums[a], xys[b], cums[b]), by_pair.get((a, b)))
            for s_a, s_b, x, y, ang in found:
                lat, lon = geo.aeqd_inverse(x, y, center)
                crossings.append(Crossing(a, b, s_a, s_b, x, y, float(lat), float(lon), ang))

    for arr in (*lls, *xys, *cums):
        arr.setflags(write=False)  # frozen means frozen: shared by every environment built from it
    length = np.array([c[-1] for c in cums])
    length.setflags(write=False)
    return Sector(name=name, route_names=names, num_routes=len(names), center=center,
                  waypoints_latlon=lls, waypoints_xy=xys, cum_dist=cums, route_length=length,
                  crossings=crossings, description=desc, flight_level=float(fl), source=source,
                  shared=shared, streams=find_streams(lls))
