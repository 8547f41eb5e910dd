"""A320 speed dynamics at a fixed flight level: the constants and the CAS <-> TAS conversion.

Every constant is configuration. The defaults are BlueSky's legacy performance model, which the authors ran;
the figures come from shared/reference/case_studies.md ("Measured in bluesky-simulator 1.1.1 at FL250").
Speeds in the state are TAS (kt); commands are CAS (kt), as in BlueSky.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from atc_torchrl.errors import ConfigError

KT = 1852.0 / 3600.0  # m/s per knot
FT = 0.3048  # m per foot

# ISA sea level and troposphere constants (BlueSky's tools/aero.py uses the same values)
P0, RHO0, T0 = 101325.0, 1.225, 288.15
LAPSE, R_AIR, G0 = -0.0065, 287.05287, 9.80665


def isa(alt_m: float) -> tuple[float, float]:
    """Pressure (Pa) and density (kg/m^3) of the ISA troposphere/lower stratosphere."""
    if alt_m < 11000.0:
        temp = T0 + LAPSE * alt_m
        p = P0 * (temp / T0) ** (-G0 / (LAPSE * R_AIR))
    else:
        temp = 216.65
        p11 = P0 * (temp / T0) ** (-G0 / (LAPSE * R_AIR))
        p = p11 * math.exp(-G0 / (R_AIR * temp) * (alt_m - 11000.0))
    return p, p / (R_AIR * temp)


def cas_to_tas(cas_kt: float, alt_ft: float) -> float:
    """Compressible CAS -> TAS (the formula of BlueSky's vcas2tas)."""
    p, rho = isa(alt_ft * FT)
    cas = cas_kt * KT
    qdyn = P0 * ((1.0 + RHO0 * cas * cas / (7.0 * P0)) ** 3.5 - 1.0)
    tas = math.sqrt(7.0 * p / rho * ((1.0 + qdyn / p) ** (2.0 / 7.0) - 1.0))
    return tas / KT


@dataclass(frozen=True)
class Dynamics:
    """Speed model of one aircraft type at one flight level. Rates in m/s^2, speeds in kt CAS."""

    name: str = "legacy"
    altitude_ft: float = 25000.0  # FL250, all case studies
    cas_init_kt: float = 251.0  # initial speed (authors' code)
    cas_decel_target_kt: float = 156.0  # target CAS of "decelerate" (authors' code)
    cas_accel_target_kt: float = 346.0  # target CAS of "accelerate" (authors' code)
    # Envelope at FL250. Legacy: does not bind between the two targets (measured), so the targets bound speed.
    cas_min_kt: float = 156.0
    cas_max_kt: float = 346.0
    accel_ms2: float = 0.5  # legacy: constant +-0.5 m/s^2 (measured)
    decel_ms2: float = 0.5

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "name" and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ConfigError(f"dynamics.{f.name} = {v!r}: must be a finite number")
        for f in ("accel_ms2", "decel_ms2", "cas_min_kt", "altitude_ft"):
            if getattr(self, f) <= 0:
                raise ConfigError(f"dynamics.{f} = {getattr(self, f)}: must be > 0")
        if self.cas_min_kt >= self.cas_max_kt:
            raise ConfigError(
                f"dynamics.cas_min_kt ({self.cas_min_kt}) must be below dynamics.cas_max_kt ({self.cas_max_kt})"
            )
        lo = max(self.cas_min_kt, self.cas_decel_target_kt)
        hi = min(self.cas_max_kt, self.cas_accel_target_kt)
        if lo >= hi:
            raise ConfigError(
                f"dynamics: the speed range [max(cas_min_kt, cas_decel_target_kt), min(cas_max_kt, "
                f"cas_accel_target_kt)] = [{lo}, {hi}] kt CAS is empty"
            )
        if not lo <= self.cas_init_kt <= hi:
            raise ConfigError(
                f"dynamics.cas_init_kt = {self.cas_init_kt}: must lie in the reachable speed range "
                f"[{lo}, {hi}] kt CAS (envelope and decelerate/accelerate targets)"
            )

    # Derived TAS figures (kt) and rates (kt/s) used by the simulator.
    def tas(self, cas_kt: float) -> float:
        return cas_to_tas(cas_kt, self.altitude_ft)

    @property
    def tas_min(self) -> float:
        return self.tas(max(self.cas_min_kt, self.cas_decel_target_kt))

    @property
    def tas_max(self) -> float:
        return self.tas(min(self.cas_max_kt, self.cas_accel_target_kt))

    @property
    def tas_init(self) -> float:
        return self.tas(self.cas_init_kt)

    @property
    def accel_kts(self) -> float:
        return self.accel_ms2 / KT

    @property
    def decel_kts(self) -> float:
        return self.decel_ms2 / KT


# BlueSky 1.1.1's OpenAP model at FL250 (measured, case_studies.md): accelerates at 0.50 m/s^2, decelerates at
# 0.50-0.55 m/s^2 (0.55 taken here, to be refined by the BlueSky calibration script), CAS 130.2-316.8 kt.
PERFORMANCE_MODELS = {
    "legacy": Dynamics(),
    "openap": Dynamics(name="openap", cas_min_kt=130.2, cas_max_kt=316.8, accel_ms2=0.5, decel_ms2=0.55),
}


def make_dynamics(model: str = "legacy", **overrides) -> Dynamics:
    """The named performance model with any constant overridden (e.g. accel_ms2=0.4)."""
    if model not in PERFORMANCE_MODELS:
        raise ConfigError(f"dynamics.model = {model!r}: unknown; choose one of {sorted(PERFORMANCE_MODELS)}")
    known = {f.name for f in fields(Dynamics)} - {"name"}
    bad = sorted(set(overrides) - known)
    if bad:
        raise ConfigError(f"dynamics: unknown field(s) {bad}; allowed: {sorted(known)}")
    return replace(PERFORMANCE_MODELS[model], **overrides)
