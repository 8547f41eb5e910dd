"""Airspace: sector files (YAML routes), their local-frame geometry, shared stretches and arrival streams, the
generated sectors, and their torch form."""

from .catalog import HELD_OUT, case_names, generated_seeds, load_sector, resolve_case
from .geo import EARTH_RADIUS_NM, aeqd_forward, aeqd_inverse, great_circle_nm
from .sector import Crossing, Sector, SectorWarning, Shared
from .tensors import SectorSet

__all__ = [
    "EARTH_RADIUS_NM", "great_circle_nm", "aeqd_forward", "aeqd_inverse",
    "Crossing", "Shared", "Sector", "SectorWarning", "load_sector", "resolve_case", "case_names",
    "generated_seeds", "generate_sector", "sector_dict", "HELD_OUT", "SectorSet",
]


def __getattr__(name):  # the generator loads on first use, so `python -m atc_torchrl.airspace.generator` runs clean
    if name in ("generate_sector", "sector_dict"):
        from . import generator

        return getattr(generator, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
