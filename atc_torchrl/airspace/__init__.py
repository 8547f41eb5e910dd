"""Airspace: sector files (YAML routes), their local-frame geometry and its torch form."""

from .geo import EARTH_RADIUS_NM, aeqd_forward, aeqd_inverse, great_circle_nm
from .sector import Crossing, Sector, case_names, load_sector, resolve_case
from .tensors import SectorSet

__all__ = [
    "EARTH_RADIUS_NM", "great_circle_nm", "aeqd_forward", "aeqd_inverse",
    "Crossing", "Sector", "load_sector", "resolve_case", "case_names", "SectorSet",
]
