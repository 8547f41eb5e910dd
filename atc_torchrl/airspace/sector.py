"""Sector = named routes (lat/lon polylines) projected once into a local AEQD frame, with their crossings.

Sector files are YAML (see cases/A.yaml):

    name: A                       # optional, default: the file name
    description: ...              # optional
    flight_level: 250             # optional, default 250
    center: [lat, lon]            # optional, default: centre of the lat/lon bounding box of all waypoints
    routes:
      - {name: R0, waypoints: [[lat, lon], [lat, lon], ...]}   # >= 2 points, degrees; name default R<i>

Routes are flown as straight lines between waypoints in the local frame (x east, y north, nm), so lengths and
crossings are computed there. Collinear overlapping segments (two routes sharing a stretch) have no single
crossing point and are not reported as crossings; loading warns (SectorWarning) about routes that are
identical or run nearly collinear, closer than the separation minimum, over a stretch.
"""

from __future__ import annotations

import math
import numbers
import os
import warnings
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from atc_torchrl.errors import ConfigError

from . import geo

_BUILTIN = ("A", "B", "C")
_MIXED = {"D": _BUILTIN}  # case D: one of A, B, C drawn uniformly per episode (done by the simulator)
_TOP_KEYS = ("name", "description", "flight_level", "center", "routes")
_ROUTE_KEYS = ("name", "waypoints")
_EPS_T = 1e-9  # tolerance on segment parameters, so a crossing exactly at a vertex is not lost
_DEDUP_NM = 1e-6  # ... and the same vertex crossing found on two adjacent segments is kept once
# Two legs overlap where they are within _OVERLAP_DEG of parallel (either way) and closer than _OVERLAP_NM:
# there a crossing point is no single place (0.1 nm of lateral offset moves it > 1 nm along the routes)
# and aircraft on the two legs side by side are already in loss of separation (the 3 nm minimum).
_OVERLAP_NM = 3.0
_OVERLAP_DEG = 5.0
_OVERLAP_MIN_NM = 1.0  # shorter shared stretches are not reported


class SectorWarning(UserWarning):
    """A sector file that loads but is probably not what its author meant (e.g. two overlapping routes)."""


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

    @classmethod
    def from_dict(cls, d, source: str = "<dict>") -> "Sector":
        return _build(d, source)

    def crossings_between(self, a: int, b: int) -> list[Crossing]:
        """Crossings of routes a and b (either order), sorted along route a."""
        lo, hi = min(a, b), max(a, b)
        found = [c for c in self.crossings if (c.route_a, c.route_b) == (lo, hi)]
        return sorted(found, key=lambda c: c.s_a if a == lo else c.s_b)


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

    _warn_overlaps(source, names, lls, xys, cums)
    crossings = []
    for a in range(len(xys)):
        for b in range(a + 1, len(xys)):
            for s_a, s_b, x, y, ang in _polyline_crossings(xys[a], cums[a], xys[b], cums[b]):
                lat, lon = geo.aeqd_inverse(x, y, center)
                crossings.append(Crossing(a, b, s_a, s_b, x, y, float(lat), float(lon), ang))

    for arr in (*lls, *xys, *cums):
        arr.setflags(write=False)  # frozen means frozen: shared by every environment built from it
    length = np.array([c[-1] for c in cums])
    length.setflags(write=False)
    return Sector(name=name, route_names=names, num_routes=len(names), center=center,
                  waypoints_latlon=lls, waypoints_xy=xys, cum_dist=cums, route_length=length,
                  crossings=crossings, description=desc, flight_level=float(fl), source=source)


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _polyline_crossings(pa, cum_a, pb, cum_b):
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
        if any(abs(s_a - o[0]) < _DEDUP_NM and abs(s_b - o[1]) < _DEDUP_NM for o in out):
            continue
        x, y = pa[i] + ti * r[i]
        ang = math.degrees(math.atan2(abs(_cross2(r[i], w[j])), float(r[i] @ w[j])))
        out.append((float(s_a), float(s_b), float(x), float(y), ang))
    return sorted(out)


def _linear_range(f0, f1, lo, hi):
    """Elementwise [u_lo, u_hi] of the u where lo <= f0 + u (f1 - f0) <= hi (empty: u_lo >= u_hi)."""
    df = f1 - f0
    flat = np.abs(df) < 1e-12
    u1, u2 = (lo - f0) / np.where(flat, 1.0, df), (hi - f0) / np.where(flat, 1.0, df)
    inside = (f0 >= lo) & (f0 <= hi)
    return (np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(u1, u2)),
            np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(u1, u2)))


def _polyline_overlaps(pa, cum_a, pb, cum_b):
    """Stretches where a leg of pb runs within _OVERLAP_NM of a leg of pa and within _OVERLAP_DEG of parallel.

    Returns [(s_b0, s_b1, s_a0, s_a1, same_way)], one per overlapping leg pair: distances along each route
    from its start, nm (s_a0 > s_a1 where the routes run opposite ways).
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
    out = []
    for i, j in zip(*np.nonzero(ok)):
        u = np.array([u_lo[i, j], u_hi[i, j]])
        s_a = cum_a[i] + np.clip(along0[i, j] + u * (along1[i, j] - along0[i, j]), 0.0, la[i])
        s_b = cum_b[j] + u * lb[j]
        out.append((float(s_b[0]), float(s_b[1]), float(s_a[0]), float(s_a[1]), bool(cos[i, j] > 0)))
    return out


def _warn_overlaps(source, names, lls, xys, cums):
    """SectorWarning for each pair of routes that are identical or share a stretch (see _OVERLAP_NM)."""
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
            found = sorted(_polyline_overlaps(xys[a], cums[a], xys[b], cums[b]))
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
                f"ill-defined; {fix}", SectorWarning, stacklevel=4)


# ---------------------------------------------------------------- loading


def case_names() -> list[str]:
    return [*_BUILTIN, *_MIXED]


def _read_yaml(text, source):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        _fail(source, "file", f"not valid YAML{where}: {problem}")


def load_sector(name_or_path) -> Sector:
    """A built-in case ("A", "B", "C", any case) or a path to a YAML sector file."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ConfigError(f"sector: got {name_or_path!r}; give a case name ({', '.join(_BUILTIN)}) or a YAML path")
    text = os.fspath(name_or_path)
    key = text.strip().upper()
    if isinstance(name_or_path, str) and key in _BUILTIN:
        res = resources.files(__package__).joinpath("cases").joinpath(f"{key}.yaml")
        return _build(_read_yaml(res.read_text(encoding="utf-8"), f"case {key}"), f"case {key}")
    if isinstance(name_or_path, str) and key in _MIXED:
        raise ConfigError(f"sector: case {key!r} is a per-episode mix of {', '.join(_MIXED[key])}, not one "
                          f"sector; use resolve_case({key!r})")
    path = Path(text).expanduser()
    looks_like_path = path.suffix.lower() in (".yaml", ".yml") or os.sep in text or "/" in text
    if not path.exists():
        if looks_like_path or not isinstance(name_or_path, str):
            raise ConfigError(f"sector file {text}: file not found")
        raise ConfigError(f"sector: unknown case {text!r}; available cases: {', '.join(case_names())}, "
                          "or give a path to a YAML sector file")
    if not path.is_file():
        raise ConfigError(f"sector file {text}: is not a file; give a path to a YAML sector file")
    try:
        content = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"sector file {text}: cannot be read ({e})") from None
    return _build(_read_yaml(content, str(path)), str(path))


def resolve_case(name_or_path) -> list[Sector]:
    """The sectors an environment may draw from: [A, B, C] for case D, else the one sector."""
    if isinstance(name_or_path, str) and name_or_path.strip().upper() in _MIXED:
        return [load_sector(n) for n in _MIXED[name_or_path.strip().upper()]]
    return [load_sector(name_or_path)]
