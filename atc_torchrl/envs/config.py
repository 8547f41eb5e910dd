"""Environment configuration: every field documented where it is declared, validated with one clear error."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Dict, Optional

from atc_torchrl.envs.simulators import SIMULATORS
from atc_torchrl.errors import ConfigError

LOS_MODES = ("continuous", "instant_relevant")
ON_LOS = ("remove", "continue")


@dataclass
class RewardConfig:
    """R(s) + R(a) of the paper; d normalised by `radius_nm` as in the authors' code (case_studies.md)."""

    alpha: float = 0.1
    delta: float = 0.05
    psi: float = 0.001
    radius_nm: float = 10.0
    # a penalty on each manoeuvre's onset (a non-hold advisory other than the aircraft's last), beside psi on
    # every non-hold step: change_psi x the manoeuvres play() counts (docs/advisories.md). 0: off (the paper)
    change_psi: float = 0.0


@dataclass
class SelectionConfig:
    """Which aircraft enter an ownship's intruder set.

    The paper's rule: same route, or a crossing route whose next shared intersection neither aircraft has
    passed. `radius_nm` adds every aircraft within that distance (default 10 nm, the reward radius; 0 = the
    paper's rule alone), so a just-passed shallow crossing stays visible. `same_route_max` and `range_nm`
    are the authors' code's extra limits (2 and 100 nm there); null disables them.
    """

    radius_nm: float = 10.0
    same_route_max: Optional[int] = None
    range_nm: Optional[float] = None


@dataclass
class BlueSkyConfig:
    """The BlueSky backend (backend: bluesky)."""

    dt_s: float = 1.0  # BlueSky's integration step (s); 12 s decisions take step_s / dt_s of them. Its CD
    # checks every second. The authors ran 12 s (coarser: speed changes integrate with ~36 m error a step).
    workdir: Optional[str] = None  # settings and navdata cache; null: $ATC_BLUESKY_WORKDIR or ~/.cache/atc_torchrl
    # BlueSky's own conflict resolution. none: off, the advisories alone fly the speeds. mvp_speed: its MVP
    # resolves the conflicts its CD predicts by speed changes only (no heading or altitude), and hold sends
    # no SPD, so between advisories BlueSky flies each aircraft's own speed with MVP's corrections (the
    # reference the evaluation CLI's policy=mvp plays; atc_torchrl/sim/bluesky.py sets it up).
    resolution: str = "none"


@dataclass
class EnvConfig:
    # a name of the simulator registry (envs/simulators.py). vector: the fast batched simulator; bluesky:
    # BlueSky flies it (one episode a process)
    simulator: str = "vector"
    case: str = "A"  # A, B, C, D (one of A/B/C per episode) or a path to a sector YAML file
    aircraft: int = 30  # aircraft per episode (the paper: 30; the scaling study 10..100)
    step_s: float = 12.0  # decision interval (s)
    arrival_min_s: float = 180.0  # per-route inter-arrival time, uniform in [min, max] in whole steps
    arrival_max_s: float = 360.0
    # traffic density as a multiplier of that arrival rate (1 = the paper's, 2 = twice as many aircraft an hour
    # per route: gaps of 90-180 s), or aircraft per hour per route ("40/h" = 3x); a range [lo, hi] draws each
    # episode's multiplier uniformly in it
    traffic: Any = 1.0
    goal_radius_nm: float = 5.0  # an aircraft leaves within this distance of its route end
    los_nm: float = 3.0  # separation minimum
    # continuous: every pair, closest approach of the two motions within each step (physical; default).
    # instant_relevant: the authors' convention, nearest selected intruder at the decision instants.
    los_mode: str = "continuous"
    on_los: str = "remove"  # remove: the aircraft leaves as a failure (authors); continue: it flies on
    max_intruders: int = 20  # K: intruder slots per ownship; the closest K are kept, overflow is counted
    # the observation (envs/features.py). paper: the paper's (route indices; the reproduction, the shipped
    # policies); relative: no route index, the encounter in the ownship's frame: the same on every sector
    features: str = "paper"
    performance: str = "legacy"  # legacy (authors) or openap: see atc_torchrl/sim/dynamics.py
    dynamics: Dict[str, float] = field(default_factory=dict)  # overrides of the performance model's constants
    # torch.compile the pairwise hot path (fuses its elementwise ops into a few kernels). Costs a one-time
    # compile per process and shape (cached on disk); worth it for long runs (docs/benchmarks.md).
    # auto: when a process runs >= 16 episodes side by side.
    compile: Any = "auto"
    # No host round trip per step (the GPU path): full-width graphs instead of compaction to the active
    # slots, both intruder selections computed and merged on the device, resets merged by mask. Same
    # trajectories for the same draws; compaction and its synchronisations only pay on the CPU.
    # auto: on for a CUDA device. (The policy follows its input's device: models/policy.py ActiveSlotsNet.)
    sync_free: Any = "auto"
    # the advisory levers (docs/advisories.md, envs/advisory.py). step: the paper's (decelerate / accelerate fly
    # toward the envelope's targets for a step, hold keeps the current speed); clearance: a target speed held
    # until changed (decelerate / accelerate move it advisory_step_kt TAS, hold keeps it)
    advisory: str = "step"
    advisory_step_kt: float = 20.0
    advisory_min_interval_s: float = 0.0  # an aircraft's advisory is kept this long after it changed; 0: off
    reward: RewardConfig = field(default_factory=RewardConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    bluesky: BlueSkyConfig = field(default_factory=BlueSkyConfig)

    def _per_hour(self, v):
        """'40/h' (aircraft per hour per route, the user's unit) -> the multiplier of the configured arrival rate."""
        from atc_torchrl.sim.scenario import per_hour

        if isinstance(v, str) and v.strip().lower().endswith("/h"):
            return round(float(v.strip()[:-2]) / per_hour(self.arrival_min_s, self.arrival_max_s, 1.0), 9)
        return v

    def _check_traffic(self):
        from atc_torchrl.sim.scenario import traffic_range

        try:
            if isinstance(self.traffic, (list, tuple)):
                self.traffic = [self._per_hour(v) for v in self.traffic]
            else:
                self.traffic = self._per_hour(self.traffic)
            lo, hi = traffic_range(self.traffic)
            ok = all(math.isfinite(x) and x > 0 for x in (lo, hi)) and lo <= hi
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"env.traffic = {self.traffic!r}: give a positive multiplier of the arrival rate "
                              f"(env.traffic=2: twice the paper's), aircraft per hour per route (env.traffic=40/h), "
                              f"or a range drawn per episode (env.traffic=[1,3])")
        if lo != hi or isinstance(self.traffic, (list, tuple)):
            self.traffic = [lo, hi]
        if round(self.arrival_min_s / hi / self.step_s) < 1:
            raise ConfigError(f"env.traffic = {self.traffic!r}: arrivals {self.arrival_min_s / hi:.1f} s apart are "
                              f"under one {self.step_s} s step; lower it or raise env.arrival_min_s")

    def __post_init__(self):
        positive = ("step_s", "arrival_min_s", "arrival_max_s", "los_nm", "goal_radius_nm")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"env.{name} = {v!r}: must be a positive number")
        for name in ("aircraft", "max_intruders"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"env.{name} = {v!r}: must be a positive integer")
        if self.arrival_min_s > self.arrival_max_s:
            raise ConfigError(
                f"env.arrival_min_s ({self.arrival_min_s}) must not exceed env.arrival_max_s ({self.arrival_max_s})"
            )
        if round(self.arrival_min_s / self.step_s) < 1:
            raise ConfigError(f"env.arrival_min_s = {self.arrival_min_s}: must be at least one step ({self.step_s} s)")
        self._check_traffic()
        from atc_torchrl.sim.dynamics import PERFORMANCE_MODELS

        if self.performance not in PERFORMANCE_MODELS:
            raise ConfigError(f"env.performance = {self.performance!r}: choose one of {sorted(PERFORMANCE_MODELS)}")
        if self.compile not in (True, False, "auto"):
            raise ConfigError(f"env.compile = {self.compile!r}: must be true, false or auto")
        if self.sync_free not in (True, False, "auto"):
            raise ConfigError(f"env.sync_free = {self.sync_free!r}: must be true, false or auto")
        if self.simulator not in SIMULATORS:
            raise ConfigError(f"env.simulator = {self.simulator!r}: choose one of {tuple(SIMULATORS)}")
        bdt = self.bluesky.dt_s
        if not (isinstance(bdt, (int, float)) and 0 < bdt <= self.step_s and abs(self.step_s / bdt - round(self.step_s / bdt)) < 1e-9):
            raise ConfigError(f"env.bluesky.dt_s = {bdt!r}: must divide env.step_s ({self.step_s} s), e.g. 1 or 12")
        from atc_torchrl.sim.bluesky import RESOLUTIONS

        if self.bluesky.resolution not in RESOLUTIONS:
            raise ConfigError(f"env.bluesky.resolution = {self.bluesky.resolution!r}: choose one of {RESOLUTIONS}")
        if self.bluesky.resolution != "none" and self.simulator != "bluesky":
            raise ConfigError(f"env.bluesky.resolution = {self.bluesky.resolution!r} is BlueSky's conflict resolution: "
                              "it needs env.simulator=bluesky")
        from atc_torchrl.envs.features import FEATURE_SETS

        if self.features not in FEATURE_SETS:
            raise ConfigError(f"env.features = {self.features!r}: choose one of {tuple(FEATURE_SETS)} (paper: the "
                              "paper's observation; relative: the same meaning on every sector)")
        if self.los_mode not in LOS_MODES:
            raise ConfigError(f"env.los_mode = {self.los_mode!r}: choose one of {LOS_MODES}")
        if self.on_los not in ON_LOS:
            raise ConfigError(f"env.on_los = {self.on_los!r}: choose one of {ON_LOS}")
        for name, v in asdict(self.reward).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"env.reward.{name} = {v!r}: must be a non-negative number")
        from atc_torchrl.envs.advisory import check_config

        check_config(self)
        if self.reward.radius_nm <= 0:
            raise ConfigError(f"env.reward.radius_nm = {self.reward.radius_nm}: must be > 0")
        sel = self.selection
        if not (isinstance(sel.radius_nm, (int, float)) and sel.radius_nm >= 0):
            raise ConfigError(f"env.selection.radius_nm = {sel.radius_nm!r}: must be >= 0 (0 = paper's rule only)")
        if sel.same_route_max is not None and (not isinstance(sel.same_route_max, int) or sel.same_route_max < 0):
            raise ConfigError(f"env.selection.same_route_max = {sel.same_route_max!r}: must be null or an integer >= 0")
        if sel.range_nm is not None and not (isinstance(sel.range_nm, (int, float)) and sel.range_nm > 0):
            raise ConfigError(f"env.selection.range_nm = {sel.range_nm!r}: must be null or > 0")

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        """Build from a plain mapping (Hydra's env group or make_env's overrides); unknown keys are errors."""
        d = dict(d)
        sub = {"reward": RewardConfig, "selection": SelectionConfig, "bluesky": BlueSkyConfig}
        for name, typ in sub.items():
            if name in d and not isinstance(d[name], typ):
                d[name] = _build(typ, d[name] or {}, f"env.{name}")
        return _build(cls, d, "env")


def _build(cls, d: dict, prefix: str):
    known = {f.name for f in fields(cls)}
    bad = sorted(set(d) - known)
    if bad:
        hint = "; env.backend is now env.simulator" if "backend" in bad and prefix == "env" else ""
        raise ConfigError(f"{prefix}: unknown field(s) {bad}; allowed: {sorted(known)}{hint}")
    return cls(**d)
