"""Traffic scenarios: which sector each episode flies and when each aircraft enters on which route.

Shared by both backends, so the same seed gives the same traffic in the vector simulator and in BlueSky.
"""

from __future__ import annotations

import warnings

import torch


def draw_arrivals(
    num_routes: torch.Tensor, aircraft: int, min_gap: int, max_gap: int, generator: torch.Generator,
    r_max: int | None = None, traffic: tuple[float, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Arrival steps and local route indices, [n, aircraft] each, ordered by arrival (slot k = k-th arrival).

    One aircraft enters on every route at step 0; after that each route draws its next inter-arrival time
    uniformly from min_gap..max_gap steps, until `aircraft` have entered (ties go to the lower route index).
    `num_routes` [n] holds each episode's route count (case D mixes sectors with 2 and 3 routes), or its count
    of arrival streams (a diverge is one stream: draw_branches then picks each arrival's route); r_max, at
    least its largest, is read from it when not given (a host read: the sync-free path passes it).
    `traffic` (lo, hi): each episode draws a traffic multiplier uniformly in [lo, hi] and divides its gaps by
    it (whole steps, at least one); None keeps the gaps as drawn (a fixed multiplier is in min_gap, max_gap).
    """
    n, r_max = num_routes.shape[0], int(num_routes.max()) if r_max is None else r_max
    device = num_routes.device
    gaps = torch.randint(min_gap, max_gap + 1, (n, r_max, aircraft), generator=generator, device=device)
    if traffic is not None:
        lo, hi = traffic
        rate = lo + (hi - lo) * torch.rand((n, 1, 1), generator=generator, device=device)
        gaps = (gaps / rate).round().clamp_min(1).long()
    gaps[:, :, 0] = 0
    times = gaps.cumsum(-1)  # [n, R, aircraft]: route r's k-th arrival step
    route = torch.arange(r_max, device=device).view(1, r_max, 1).expand_as(times)
    # Sort key: arrival step, then route. Routes an episode's sector lacks sort last and are never taken.
    missing = route >= num_routes.view(n, 1, 1)
    key = torch.where(missing, torch.iinfo(torch.int64).max // 2, times * r_max + route)
    order = key.flatten(1).argsort(dim=1)[:, :aircraft]
    return times.flatten(1).gather(1, order), route.flatten(1).gather(1, order)


def draw_branches(stream: torch.Tensor, routes: torch.Tensor, branches: torch.Tensor,
                  generator: torch.Generator) -> torch.Tensor:
    """The local route of each arrival of draw_arrivals' streams `stream` [n, A]: a branch of its stream drawn
    uniformly (a diverge is one stream: its aircraft enter once, then take a branch). routes [n, S, B]: each
    episode's streams' local routes (-1 padding); branches [n, S]: their counts."""
    n, s, b = routes.shape
    count = branches.gather(1, stream)
    pick = (torch.rand(stream.shape, generator=generator, device=stream.device) * count).long()
    pick = torch.minimum(pick, count - 1)  # rand < 1, but its float product may round up to the count
    return routes.reshape(n, s * b).gather(1, stream * b + pick)


def arrival_gap_steps(arrival_min_s: float, arrival_max_s: float, step_s: float) -> tuple[int, int]:
    """Inter-arrival bounds in whole steps (3-6 min in 12 s steps -> 15..30)."""
    return round(arrival_min_s / step_s), round(arrival_max_s / step_s)


def traffic_range(traffic) -> tuple[float, float]:
    """env.traffic as (lo, hi) multipliers of the configured arrival rate: a number is (x, x)."""
    if isinstance(traffic, (int, float)) and not isinstance(traffic, bool):
        return float(traffic), float(traffic)
    lo, hi = traffic
    return float(lo), float(hi)


def per_hour(arrival_min_s: float, arrival_max_s: float, multiplier: float) -> float:
    """Mean arrivals per hour on one route at a traffic multiplier (uniform gaps in [min, max] s)."""
    return 3600.0 * multiplier / ((arrival_min_s + arrival_max_s) / 2)


class TrafficWarning(UserWarning):
    """Demand over what the sector can hold: arrivals closer than the separation minimum on a route, or a shared
    stretch or crossing over its capacity (sim/capacity.py)."""


def route_capacity_line(cfg, multiplier: float, tas_kt: float) -> str | None:
    """The densest arrivals on a route entering closer than the separation minimum (at the entry speed), as a
    line: those aircraft are in loss of separation on entry, whatever any policy does. None when they do not."""
    gap_s = round(cfg.arrival_min_s / multiplier / cfg.step_s) * cfg.step_s
    gap_nm = gap_s * tas_kt / 3600.0
    if gap_nm >= cfg.los_nm:
        return None
    return (f"env.traffic: arrivals {gap_s:.0f} s apart on a route enter {gap_nm:.1f} nm apart at {tas_kt:.0f} kt, "
            f"under the {cfg.los_nm} nm minimum: demand over the route's capacity "
            f"({per_hour(cfg.arrival_min_s, cfg.arrival_max_s, multiplier):.1f} aircraft/h per route on average)")


def check_route_capacity(cfg, multiplier: float, tas_kt: float, stacklevel: int = 3) -> str | None:
    """route_capacity_line as a TrafficWarning; -> the line, or None."""
    line = route_capacity_line(cfg, multiplier, tas_kt)
    if line:
        warnings.warn(line, TrafficWarning, stacklevel=stacklevel)
    return line
