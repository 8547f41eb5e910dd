"""Spherical-earth helpers in nautical miles (numpy, vectorised, broadcasting).

Sphere of radius 6371 km = 3440.065 nm. The reference route lengths (docs/reference/case_studies.md)
fit this sphere to their rounding (e.g. B's R0: 111.469 nm -> 111.5), whereas BlueSky's WGS84-radius
convention (rwgs84 at the mean latitude) gives 111.434 nm -> 111.4, so the plain sphere is used.

Local frame: azimuthal-equidistant (AEQD) projection about a sector centre, x east, y north, in nm.
It keeps distances from the centre exact and straight routes within ~0.02 nm of the great circle at
sector scale, unlike an equirectangular lat/lon scaling (errors of ~2 nm).
"""

import numpy as np

EARTH_RADIUS_NM = 6371000.0 / 1852.0  # 3440.065 nm


def great_circle_nm(lat1, lon1, lat2, lon2):
    """Great-circle distance in nm between points given in degrees (any broadcastable shapes)."""
    p1, l1, p2, l2 = (np.radians(np.asarray(v, dtype=np.float64)) for v in (lat1, lon1, lat2, lon2))
    dl = l2 - l1
    # atan2 form: accurate for tiny and near-antipodal separations alike (haversine is not).
    num = np.hypot(np.cos(p2) * np.sin(dl), np.cos(p1) * np.sin(p2) - np.sin(p1) * np.cos(p2) * np.cos(dl))
    den = np.sin(p1) * np.sin(p2) + np.cos(p1) * np.cos(p2) * np.cos(dl)
    return EARTH_RADIUS_NM * np.arctan2(num, den)


def aeqd_forward(lat, lon, center):
    """lat/lon degrees -> local (x east, y north) nm, AEQD about center=(lat0, lon0). Returns [..., 2]."""
    p0, l0 = np.radians(center[0]), np.radians(center[1])
    p, l = np.radians(np.asarray(lat, dtype=np.float64)), np.radians(np.asarray(lon, dtype=np.float64))
    dl = l - l0
    east = np.cos(p) * np.sin(dl)
    north = np.cos(p0) * np.sin(p) - np.sin(p0) * np.cos(p) * np.cos(dl)
    sin_c = np.hypot(east, north)
    cos_c = np.sin(p0) * np.sin(p) + np.cos(p0) * np.cos(p) * np.cos(dl)
    c = np.arctan2(sin_c, cos_c)  # angular distance from the centre
    # scale c / sin(c) -> 1 at the centre; guard the 0/0 there.
    k = np.where(sin_c > 1e-15, c / np.where(sin_c > 1e-15, sin_c, 1.0), 1.0)
    return np.stack([EARTH_RADIUS_NM * k * east, EARTH_RADIUS_NM * k * north], axis=-1)


def aeqd_inverse(x, y, center):
    """Local (x east, y north) nm -> (lat, lon) degrees, inverse of aeqd_forward. lon in [-180, 180)."""
    p0, l0 = np.radians(center[0]), np.radians(center[1])
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    rho = np.hypot(x, y)
    c = rho / EARTH_RADIUS_NM
    safe = np.where(rho > 0, rho, 1.0)
    sin_lat = np.cos(c) * np.sin(p0) + np.where(rho > 0, y * np.sin(c) * np.cos(p0) / safe, 0.0)
    lat = np.arcsin(np.clip(sin_lat, -1.0, 1.0))
    lon = l0 + np.arctan2(x * np.sin(c), rho * np.cos(p0) * np.cos(c) - y * np.sin(p0) * np.sin(c))
    lon = np.where(rho > 0, lon, l0)
    lon_deg = (np.degrees(lon) + 180.0) % 360.0 - 180.0
    return np.degrees(lat), lon_deg


def initial_bearing_deg(lat1, lon1, lat2, lon2):
    """Initial great-circle course (deg, 0 = north, clockwise) from point 1 to point 2."""
    p1, l1, p2, l2 = (np.radians(np.asarray(v, dtype=np.float64)) for v in (lat1, lon1, lat2, lon2))
    dl = l2 - l1
    y = np.sin(dl) * np.cos(p2)
    x = np.cos(p1) * np.sin(p2) - np.sin(p1) * np.cos(p2) * np.cos(dl)
    return np.degrees(np.arctan2(y, x)) % 360.0
