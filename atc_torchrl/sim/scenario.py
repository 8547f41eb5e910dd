"""Traffic scenarios: which sector each episode flies and when each aircraft enters on which route.

Shared by both backends, so the same seed gives the same traffic in the vector simulator and in BlueSky.
"""

from __future__ import annotations

import torch


def draw_arrivals(
    num_routes: torch.Tensor, aircraft: int, min_gap: int, max_gap: int, generator: torch.Generator,
    r_max: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Arrival steps and local route indices, [n, aircraft] each, ordered by arrival (slot k = k-th arrival).

    One aircraft enters on every route at step 0; after that each route draws its next inter-arrival time
    uniformly from min_gap..max_gap steps, until `aircraft` have entered (ties go to the lower route index).
    `num_routes` [n] holds each episode's route count (case D mixes sectors with 2 and 3 routes); r_max, at
    least its largest, is read from it when not given (a host read: the sync-free path passes it).
    """
    n, r_max = num_routes.shape[0], int(num_routes.max()) if r_max is None else r_max
    device = num_routes.device
    gaps = torch.randint(min_gap, max_gap + 1, (n, r_max, aircraft), generator=generator, device=device)
    gaps[:, :, 0] = 0
    times = gaps.cumsum(-1)  # [n, R, aircraft]: route r's k-th arrival step
    route = torch.arange(r_max, device=device).view(1, r_max, 1).expand_as(times)
    # Sort key: arrival step, then route. Routes an episode's sector lacks sort last and are never taken.
    missing = route >= num_routes.view(n, 1, 1)
    key = torch.where(missing, torch.iinfo(torch.int64).max // 2, times * r_max + route)
    order = key.flatten(1).argsort(dim=1)[:, :aircraft]
    return times.flatten(1).gather(1, order), route.flatten(1).gather(1, order)


def arrival_gap_steps(arrival_min_s: float, arrival_max_s: float, step_s: float) -> tuple[int, int]:
    """Inter-arrival bounds in whole steps (3-6 min in 12 s steps -> 15..30)."""
    return round(arrival_min_s / step_s), round(arrival_max_s / step_s)
