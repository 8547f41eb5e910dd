"""Demand against capacity where a sector's routes meet: shared stretches (merges) and crossings.

Speed control spaces aircraft but cannot hold them, so where the mean demand of the arrival streams exceeds
what a place can pass at the separation minimum, some of those aircraft lose separation whatever a policy
does. The env reports such traffic (a TrafficWarning per line, ATCEnv.capacity_report) instead of running it
silently. Mean-rate bounds (a fluid model, no queueing): a line means over capacity; no line does not mean
that no manoeuvre is needed.
- A shared stretch passes at most v / los aircraft an hour in trail (entry speed v, minimum los), fed by the
  summed demand of the routes that fly it.
- A crossing point at angle theta is blocked by each aircraft for t = los / (v cos(theta / 2)): two aircraft
  at the same speed t apart at the point pass at the minimum (angles over MAX_ANGLE_DEG count as it: head-on
  there is no such time). Its occupancy (both routes' rates times t) over 1 is over capacity.
Rates are the mean arrivals an hour of each stream (sim/scenario.py per_hour: 1x = the paper's), split evenly
over a diverging stream's branches.
"""

from __future__ import annotations

import math
import warnings

from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.sim.dynamics import make_dynamics
from atc_torchrl.sim.scenario import (TrafficWarning, check_route_capacity, per_hour, route_capacity_line,
                                      traffic_range)

MAX_ANGLE_DEG = 170.0  # the widest crossing the sector generator makes; wider ones are taken as this one
MAX_WARNINGS = 5  # TrafficWarnings an env's init gives at most (the rest counted in one)
_AT_NM = 1e-3  # a crossing this close to a shared stretch's end is its merge or diverge point


def route_rates(sector, stream_rate: float) -> list[float]:
    """Mean arrivals an hour on each route of `sector`: its stream's rate over the stream's branches."""
    rates = [0.0] * sector.num_routes
    for stream in sector.streams:
        for r in stream:
            rates[r] = stream_rate / len(stream)
    return rates


def merge_lines(sector, rates, v_kt: float, los_nm: float) -> list[str]:
    """The shared stretches whose summed demand exceeds the in-trail capacity v / los (aircraft an hour).

    Routes flying one point of a stretch are that route and every route sharing a stretch with it there (a
    three-way merge sums three); each set of routes is reported once, where its demand is largest. Routes of
    one stream (a diverge's common start) are the route check's (scenario.py check_route_capacity)."""
    capacity = v_kt / los_nm
    stream_of = {r: i for i, st in enumerate(sector.streams) for r in st}
    spans = {r: [] for r in range(sector.num_routes)}  # route -> [(lo, hi, partner)] along it
    for sh in sector.shared:
        spans[sh.route_a].append((sh.a0, sh.a1, sh.route_b))
        spans[sh.route_b].append((sh.b0, sh.b1, sh.route_a))
    seen, lines = set(), []
    for a, own in spans.items():
        for x, _, _ in own:  # the largest sum is reached at the start of some stretch
            members = frozenset([a] + [p for lo, hi, p in own if lo <= x < hi])
            demand = sum(rates[r] for r in members)
            if members in seen or len({stream_of[r] for r in members}) < 2 or demand <= capacity:
                continue
            seen.add(members)
            names = " + ".join(sector.route_names[r] for r in sorted(members))
            lines.append(f"sector {sector.name}: {names} fly a shared stretch ({sector.route_names[a]} from "
                         f"{x:.0f} nm): {demand:.1f} aircraft/h into it, over its in-trail capacity of "
                         f"{capacity:.1f} aircraft/h ({los_nm:g} nm at {v_kt:.0f} kt)")
    return lines


def block_s(angle_deg: float, v_kt: float, los_nm: float) -> float:
    """Seconds an aircraft blocks a crossing at `angle_deg` for the other route (same speeds v_kt)."""
    half = math.radians(min(angle_deg, MAX_ANGLE_DEG) / 2.0)
    return 3600.0 * los_nm / (v_kt * math.cos(half))


def crossing_lines(sector, rates, v_kt: float, los_nm: float) -> list[str]:
    """The crossings whose occupancy (both routes' rates times block_s) exceeds 1; merge and diverge points
    (a shared stretch's ends) are the stretch's (merge_lines)."""
    lines = []
    for c in sector.crossings:
        sh = next((s for s in sector.shared if (s.route_a, s.route_b) == (c.route_a, c.route_b)), None)
        if sh is not None and min(abs(c.s_a - sh.a0), abs(c.s_a - sh.a1)) < _AT_NM:
            continue
        t = block_s(c.angle_deg, v_kt, los_nm)
        demand = rates[c.route_a] + rates[c.route_b]
        occupancy = demand * t / 3600.0
        if occupancy > 1.0:
            lines.append(f"sector {sector.name}: crossing {sector.route_names[c.route_a]} x "
                         f"{sector.route_names[c.route_b]} at {c.angle_deg:.0f} deg: {demand:.1f} aircraft/h "
                         f"through it, each blocking it {t:.0f} s ({los_nm:g} nm at {v_kt:.0f} kt at that angle): "
                         f"occupancy {occupancy:.2f}, over its capacity of {3600.0 / t:.1f} aircraft/h")
    return lines


def demand_report(sectors, cfg, multiplier: float, tas_kt: float | None = None) -> list[str]:
    """One line per shared stretch or crossing whose mean demand at traffic `multiplier` exceeds its capacity,
    for the sectors of a SectorSet (or a list of Sector); cfg: EnvConfig (arrival bounds, los_nm); tas_kt:
    the entry speed (default: the performance model's)."""
    tas_kt = _entry_speed(cfg) if tas_kt is None else tas_kt
    rate = per_hour(cfg.arrival_min_s, cfg.arrival_max_s, multiplier)
    lines = []
    for sector in getattr(sectors, "sectors", sectors):
        rates = route_rates(sector, rate)
        lines += merge_lines(sector, rates, tas_kt, cfg.los_nm) + crossing_lines(sector, rates, tas_kt, cfg.los_nm)
    return [f"env.traffic: {line} (traffic {multiplier:g}x: {rate:.1f} aircraft/h per route)" for line in lines]


def capacity_lines(cfg, sectors=None) -> list[str]:
    """Everything over capacity at env config `cfg`'s densest traffic (the top of a range): the routes' entry
    gaps (scenario.py route_capacity_line), then demand_report; for a report (the evaluate command)."""
    hi = traffic_range(cfg.traffic)[1]
    tas_kt = _entry_speed(cfg)
    route = route_capacity_line(cfg, hi, tas_kt)
    sectors = SectorSet(resolve_case(cfg.case)) if sectors is None else sectors
    return ([route] if route else []) + demand_report(sectors, cfg, hi, tas_kt)


def report_capacity(sectors, cfg, multiplier: float, tas_kt: float) -> list[str]:
    """capacity_lines at traffic `multiplier`, each also a TrafficWarning (a pool of generated sectors at 3x
    has dozens: past MAX_WARNINGS one warning counts the rest): what ATCEnv's init reports; -> every line
    (ATCEnv.capacity_report)."""
    route = check_route_capacity(cfg, multiplier, tas_kt, stacklevel=4)
    lines = demand_report(sectors, cfg, multiplier, tas_kt)
    shown = lines if len(lines) <= MAX_WARNINGS else lines[: MAX_WARNINGS - 1]
    for line in shown:
        warnings.warn(line, TrafficWarning, stacklevel=4)
    if len(shown) < len(lines):
        warnings.warn(f"env.traffic: {len(lines) - len(shown)} more shared stretches or crossings over capacity at "
                      f"traffic {multiplier:g}x (env.capacity_report, or sim.capacity.capacity_lines(env config), "
                      f"lists them all)", TrafficWarning, stacklevel=4)
    return ([route] if route else []) + lines


def _entry_speed(cfg) -> float:
    return make_dynamics(cfg.performance, **cfg.dynamics).tas_init
