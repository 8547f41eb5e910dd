"""Flying a plan: the tracker that turns planned passage times into advisories, and an offline flight of a
whole episode on the vector simulator's exact kinematics, with the environment's separation check.

The tracker (vectorised over aircraft): the speed to hold is the plan's mean speed over a window of H s
centred on the end of the step (so a planned speed change starts H / 2 early and is half done at its knot),
plus a correction for the distance ahead of or behind the plan beyond a deadband; it accelerates or
decelerates when the speed is more than half a step's speed change away from that, and holds otherwise.

The flight repeats the environment's step (envs/physics.py): the simulator's motion, each active pair's
closest approach within the step against los_nm (an aircraft in LOS leaves as a failure), departures at the
goal radius, arrivals at their step. It records each step's advisories and distances, which the policy
replays, so the episode flown in the environment is the one checked here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from atc_torchrl.envs.separation import closest_approach
from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD


@dataclass(frozen=True)
class TrackConfig:
    window_s: float = 120.0  # H: the plan's speed is averaged over H s around the step's end
    gain_s: float = 120.0  # the distance off the plan is made up in about this many seconds
    deadband_nm: float = 0.3  # closer than this to the plan: no correction


def knot_tensors(knots_s: list, knots_t: list, k: int):
    """Padded [N, k] knots (s, t): past the last knot the plan goes on at its last speed."""
    n = len(knots_s)
    s, t = torch.zeros(n, k, dtype=torch.float64), torch.zeros(n, k, dtype=torch.float64)
    for i, (ks, kt) in enumerate(zip(knots_s, knots_t)):
        ks, kt = torch.as_tensor(ks, dtype=torch.float64), torch.as_tensor(kt, dtype=torch.float64)
        pace = (kt[-1] - kt[-2]) / (ks[-1] - ks[-2]).clamp_min(1e-9)
        extra = torch.arange(1, k - len(ks) + 1, dtype=torch.float64) * 1000.0
        s[i] = torch.cat([ks, ks[-1] + extra])
        t[i] = torch.cat([kt, kt[-1] + extra * pace])
    return s, t


def plan_s(ks: torch.Tensor, kt: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The planned distance (nm) [N] at times t [N] (s): linear between knots, 0 before the entry."""
    t = t.to(torch.float64).unsqueeze(-1)
    k = torch.searchsorted(kt.contiguous(), t.contiguous(), right=True).clamp(1, kt.shape[-1] - 1)
    t0, t1 = kt.gather(-1, k - 1), kt.gather(-1, k)
    s0, s1 = ks.gather(-1, k - 1), ks.gather(-1, k)
    w = ((t - t0) / (t1 - t0).clamp_min(1e-9)).clamp(0.0, 1.0)
    return torch.where(t < kt[..., :1], 0.0, s0 + w * (s1 - s0)).squeeze(-1)


def track(ks, kt, s, v, t_now: torch.Tensor, step_s: float, kinematics, cfg: TrackConfig, prev=None):
    """Advisories [N] for aircraft at distance s and TAS v (kt) at time t_now (s), to follow the plan
    (kinematics: the simulator's VectorKinematics, for its speed change a step and its two target speeds;
    prev: the last advisories, HOLD when None)."""
    quantum_kt, v_acc, v_dec = kinematics.accel * step_s, kinematics.tas_acc, kinematics.tas_dec
    t1 = t_now + step_s
    h = cfg.window_s
    lo = torch.maximum(t1 - h / 2, kt[..., 0])  # from the entry on: before it the plan stands still
    v_ff = (plan_s(ks, kt, lo + h) - plan_s(ks, kt, lo)) * 3600.0 / h
    err = plan_s(ks, kt, t1) - (s.double() + v.double() * step_s / 3600.0)  # nm ahead of where holding leads
    err = err.sign() * (err.abs() - cfg.deadband_nm).clamp_min(0.0)
    want = v_ff + err * 3600.0 / cfg.gain_s
    half = quantum_kt / 2
    vd = v.double()
    # a run of one advisory goes on while the speed is short of the wanted one (fewer, longer manoeuvres);
    # at the speed an advisory targets it changes nothing but the count of speed changes: hold instead
    prev = torch.full_like(vd, HOLD, dtype=torch.long) if prev is None else prev
    acc = (want > vd + torch.where(prev == ACCELERATE, 0.0, half)) & (vd < v_acc - 1e-3)
    dec = (want < vd - torch.where(prev == DECELERATE, 0.0, half)) & (vd > v_dec + 1e-3)
    return torch.where(acc, ACCELERATE, torch.where(dec, DECELERATE, HOLD)).long()


@dataclass
class Flight:
    """One episode flown offline: advisories and distances per step [T, M], outcome per aircraft."""

    actions: torch.Tensor
    s: torch.Tensor
    success: torch.Tensor
    los: torch.Tensor
    los_pairs: list
    exit_t: torch.Tensor
    closest: float  # the smallest distance of any two aircraft in the sector (nm)

    @property
    def score(self) -> int:
        return int(self.success.sum())

    @property
    def flight_time(self) -> float:
        return float(self.exit_t.sum())


def fly(sectors, kinematics, v0: float, route, arrival, step_s, los_nm, goal_nm, max_steps, plan=None,
        cfg: TrackConfig = TrackConfig()) -> Flight:
    """Fly one episode (route, arrival [M], global routes and arrival steps) with the tracker following `plan`
    ((knots_s, knots_t) padded [M, K]), or holding every speed when None; v0: the entry TAS (kt)."""
    m = route.shape[0]
    dev = sectors.device
    route, arrival = route.to(dev), arrival.to(dev)
    s = torch.zeros(1, m, device=dev)
    v = torch.full((1, m), v0, device=dev)
    entered = (arrival == 0).unsqueeze(0)
    left = torch.zeros_like(entered)
    los = torch.zeros_like(entered)
    success = torch.zeros_like(entered)
    start = sectors.locate(route, torch.zeros(m, device=dev)).unsqueeze(0)
    pos = start.clone()
    end = (sectors.length[route] - goal_nm).unsqueeze(0)
    exit_t = torch.zeros(m, dtype=torch.float64)
    acts, dist, pairs, closest = [], [], [], float("inf")
    for t in range(max_steps):
        active = entered & ~left
        if plan is None:
            action = torch.full((1, m), HOLD, dtype=torch.long, device=dev)
        else:
            tnow = torch.full((m,), t * step_s, dtype=torch.float64)
            action = track(plan[0], plan[1], s[0].cpu(), v[0].cpu(), tnow, step_s, kinematics, cfg,
                           acts[-1].cpu() if acts else None).unsqueeze(0).to(dev)
        action = torch.where(active, action, HOLD)
        acts.append(action[0])
        dist.append(s[0])
        s1, v1, _ = kinematics.advance(s, v, action, active)
        p1 = sectors.locate(route.unsqueeze(0), s1)
        d = closest_approach(pos, p1, active.float())
        los_now = active & (d.amin(-1) < los_nm)
        closest = min(closest, float(d.min()))
        if bool(los_now.any()):
            ii, jj = torch.nonzero(torch.triu(d[0] < los_nm, 1), as_tuple=True)
            pairs += [(int(a), int(b)) for a, b in zip(ii, jj)]
        reached = active & (s1 >= end)
        los |= los_now
        success |= reached & ~los
        out = (reached & ~los_now)[0].cpu()
        exit_t[out] = (t + 1 - arrival.cpu()[out]).double() * step_s
        left = left | reached | los_now
        s, v = s1, v1
        entering = ~entered & (arrival == t + 1).unsqueeze(0)
        entered = entered | entering
        pos = torch.where(entering.unsqueeze(-1), start, p1)
        if bool((entered & left).all()):
            break
    return Flight(torch.stack(acts), torch.stack(dist), success[0], los[0], sorted(set(pairs)), exit_t, closest)

