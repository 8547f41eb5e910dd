"""A320 speed dynamics at a fixed flight level: the constants and the CAS <-> TAS conversion.

Every constant is configuration. The defaults are BlueSky's legacy performance model, which the authors ran;
the figures come from docs/reference/case_studies.md ("Measured in bluesky-simulator 1.1.1 at FL250").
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


def _airspeed(v_kt: float, p_from: float, rho_from: float, p_to: float, rho_to: float) -> float:
    """The airspeed with the same impact pressure in another air state (compressible, isentropic): CAS and
    TAS are the same impact pressure seen in sea-level ISA air and in the air at altitude."""
    v = v_kt * KT
    qdyn = p_from * ((1.0 + rho_from * v * v / (7.0 * p_from)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * p_to / rho_to * ((1.0 + qdyn / p_to) ** (2.0 / 7.0) - 1.0)) / KT


def cas_to_tas(cas_kt: float, alt_ft: float) -> float:
    """Compressible CAS -> TAS (the formula of BlueSky's vcas2tas)."""
    return _airspeed(cas_kt, P0, RHO0, *isa(alt_ft * FT))


def tas_to_cas(tas_kt: float, alt_ft: float) -> float:
    """Compressible TAS -> CAS, the inverse of cas_to_tas (BlueSky's vtas2cas)."""
    return _airspeed(tas_kt, *isa(alt_ft * FT), P0, RHO0)


@dataclass(frozen=True)
class Dynamics:
    """Speed model of one aircraft type at one flight level. Rates in m/s^2, speeds in kt CAS."""

    name: str = "legacy"
    altitude_ft: float = 25000.0  # FL250, all case studies
    cas_init_kt: float = 251.0  # initial speed (authors' code)
    cas_decel_target_kt: float = 156.0  # target CAS of "decelerate" (authors' code)
    cas_accel_target_kt: float = 346.0  # target CAS of "accelerate" (authors' code)
    # Envelope at FL250. Legacy: wider than the two targets (measured), so the targets bound speed.
    cas_min_kt: float = 154.77
    cas_max_kt: float = 346.8
    accel_ms2: float = 0.5  # legacy: constant +-0.5 m/s^2 (measured)
    decel_ms2: float = 0.5
    # ((TAS kt, rate m/s^2), ...), TAS increasing: a speed-dependent rate for both directions, replacing
    # accel_ms2 / decel_ms2 (BlueSky's OpenAP: max(0.5, (max thrust - drag) / mass)); empty: constant rates.
    rate_profile: tuple = ()

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name not in ("name", "rate_profile") and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ConfigError(f"dynamics.{f.name} = {v!r}: must be a finite number")
        prof = self.rate_profile
        try:
            pts = [(float(a), float(b)) for a, b in prof]
        except (TypeError, ValueError):
            pts = None
        if pts is None or (pts and not (all(b > 0 and math.isfinite(a + b) for a, b in pts)
                                        and all(p[0] < q[0] for p, q in zip(pts, pts[1:])))):
            raise ConfigError(
                f"dynamics.rate_profile = {prof!r}: must be [[tas_kt, rate_ms2], ...] with increasing TAS and "
                "positive rates (or [] for constant rates)"
            )
        object.__setattr__(self, "rate_profile", tuple(pts))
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

    def cas(self, tas_kt: float) -> float:
        return tas_to_cas(tas_kt, self.altitude_ft)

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

    @property
    def rate_range_kts(self) -> tuple[float, float]:
        """Smallest and largest speed-change rate (kt/s) the model produces."""
        rates = [r for _, r in self.rate_profile] or [self.accel_ms2, self.decel_ms2]
        return min(rates) / KT, max(rates) / KT


# Measured in bluesky-simulator 1.1.1, A320 at FL250, by scripts/calibrate_bluesky.py (README "BlueSky"):
# - legacy: constant 0.5 m/s^2 both ways; envelope 154.77-346.8 kt CAS, so the 156 / 346 kt targets bind.
# - OpenAP: rate max(0.5, (max thrust - drag) / mass), the same both ways: 0.5 m/s^2 above ~355 kt TAS and
#   below ~215, up to 0.561 near 275 kt TAS (profile below, at the creation mass; fuel burn raises it
#   slightly over an episode); envelope 130.24-316.85 kt CAS, so "accelerate" stops at 316.85.
OPENAP_RATE_PROFILE = (
    (215.1, 0.5), (225.4, 0.5114), (235.2, 0.5302), (244.9, 0.5437), (255.0, 0.5534), (264.8, 0.559),
    (274.8, 0.5613), (285.2, 0.5605), (295.2, 0.5571), (304.9, 0.5515), (315.0, 0.5435), (325.0, 0.5338),
    (334.7, 0.5225), (344.7, 0.5094), (355.0, 0.5002), (365.2, 0.5),
)
PERFORMANCE_MODELS = {
    "legacy": Dynamics(),
    "openap": Dynamics(name="openap", cas_min_kt=130.24, cas_max_kt=316.85, rate_profile=OPENAP_RATE_PROFILE),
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
