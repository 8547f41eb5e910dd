"""Record one episode decision by decision, for its replay (the figures: evaluation/recording_figures.py; the
command: `python -m atc_torchrl replay`, commands/replay.py).

Frame f is the traffic at decision instant f (f = 0 .. T, T = the episode's steps): every slot's position and
heading, which aircraft are active, and the advisory each active one got at that instant (flown over the step
f -> f+1; none at T). Positions are the env's state (`env.state["pos"]`): the observation's positions where
an aircraft is active, and also where an aircraft was removed in the step that ended at f (on_los=remove: the
observation no longer shows it). A loss of separation is the env's own record: the pairs that entered
`env.state["los_pairs"]` in the step ending at frame f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from atc_torchrl.airspace import Sector
from atc_torchrl.envs.separation import FAR, closest_approach

ACTIONS = ("decelerate", "hold", "accelerate")  # the env's action indices 0, 1, 2
NO_ACTION = -1  # an inactive slot, or the episode's last frame


@dataclass(eq=False)
class Episode:
    """One recorded episode; arrays over frames F = T + 1 and slots M (slot k = the k-th aircraft to enter)."""

    sector: Sector  # the episode's sector (case D: the one drawn for it)
    route: np.ndarray  # [M] each slot's route, an index into sector.route_names
    position: np.ndarray  # [F, M, 2] local nm (x east, y north)
    s: np.ndarray  # [F, M] distance flown along the route, nm
    heading: np.ndarray  # [F, M, 2] unit direction of travel along the route
    active: np.ndarray  # [F, M] bool: in the sector at frame f (the observation's mask)
    action: np.ndarray  # [F, M] int: the advisory given at frame f (0/1/2), NO_ACTION where none
    los_new: np.ndarray  # [F, M] bool: the aircraft's loss of separation happened in the step ending at f
    los_pairs: list  # (frame, i, j), i < j: the pair came under los_nm in the step ending at that frame
    closest: np.ndarray  # [T, M, M] closest approach (nm) of each pair within step f -> f+1; inf: not both active
    score: np.ndarray  # [F] aircraft at their goal without a LOS so far (the paper's score)
    los_aircraft: np.ndarray  # [F] aircraft in a LOS so far
    stats: dict  # the env's statistics of the episode (score, los_aircraft, los_pairs, ...)
    step_s: float
    los_nm: float
    removed_on_los: bool  # env.on_los == "remove": an aircraft in LOS leaves the sector
    env_seed: int

    @property
    def steps(self) -> int:
        return self.position.shape[0] - 1

    @property
    def aircraft(self) -> int:
        return self.position.shape[1]

    def route_name(self, slot: int) -> str:
        return self.sector.route_names[int(self.route[slot])]


def _snapshot(env, td) -> dict:
    st = env.state
    route, s = st["route"][0], st["s"][0]
    _, heading = env.sectors.locate(route, s, with_heading=True)
    return {"position": st["pos"][0].clone(), "s": s.clone(), "heading": heading, "active": td.get(("agents", "mask"))[0].clone(),
            "los": st["los"][0].clone(), "los_pairs": st["los_pairs"][0].clone(), "score": st["success"][0].sum()}


@torch.no_grad()
def record(env, policy) -> Episode:
    """Play one episode of `env` (num_envs = 1, from a fresh reset, to its first end) with `policy`."""
    if env.num_envs != 1:
        raise ValueError("record needs an environment with num_envs = 1")
    if hasattr(policy, "bind_env"):  # a policy that reads the episode in advance (the oracle), as play() does
        policy.bind_env(env)
    td = env.reset()
    frames, actions = [_snapshot(env, td)], []
    while not bool(td["done"]):
        td = policy(td)
        actions.append(torch.where(td.get(("agents", "mask"))[0], td.get(("agents", "action"))[0], NO_ACTION))
        td = env.step(td)["next"]
        frames.append(_snapshot(env, td))
    f = {k: torch.stack([x[k] for x in frames]).cpu() for k in frames[0]}
    m = f["active"].shape[1]
    action = torch.stack([*actions, torch.full((m,), NO_ACTION, dtype=torch.long, device=actions[0].device)]).cpu()
    # what the env counted in each step: the per-aircraft LOS flags and the pairs, as they first appear
    los_new = f["los"] & ~torch.cat([torch.zeros_like(f["los"][:1]), f["los"][:-1]])
    pairs_new = (f["los_pairs"] > 0) & ~(torch.cat([torch.zeros_like(f["los_pairs"][:1]), f["los_pairs"][:-1]]) > 0)
    # the same closest approach of linear motions the env's continuous LOS check uses, over every step at once
    closest = closest_approach(f["position"][:-1], f["position"][1:], f["active"][:-1].float())
    closest = torch.where(closest >= FAR, torch.inf, closest)
    sector = env.sectors.sectors[int(env.state["sector"][0])]
    route = env.state["route"][0].cpu() - int(env.sectors.route_offset[int(env.state["sector"][0])])
    return Episode(
        sector=sector, route=route.numpy(), position=f["position"].numpy(), s=f["s"].numpy(), heading=f["heading"].numpy(),
        active=f["active"].numpy(), action=action.numpy(), los_new=los_new.numpy(),
        los_pairs=[tuple(int(v) for v in p) for p in pairs_new.nonzero().tolist()],
        closest=closest.numpy(), score=f["score"].numpy(), los_aircraft=f["los"].sum(-1).numpy(),
        stats={k: int(v) for k, v in td["stats"].items()}, step_s=float(env.cfg.step_s),
        los_nm=float(env.cfg.los_nm), removed_on_los=env.cfg.on_los == "remove", env_seed=int(env.seed_value),
    )


def events(ep: Episode, near_nm: float) -> dict:
    """The episode's losses of separation and near encounters, for a reader (JSON-ready).

    los: one entry per LOS pair (step = the frame it is drawn at, the step ending there), with both aircraft's
    routes and their closest approach in that step. near: every other pair whose closest approach in some
    step was under near_nm, once per pair, at the step of its minimum."""
    los = [{"step": f, "time_s": f * ep.step_s, "aircraft": [i, j], "routes": [ep.route_name(i), ep.route_name(j)],
            "closest_nm": round(float(ep.closest[f - 1, i, j]), 3)} for f, i, j in ep.los_pairs]
    d = torch.from_numpy(ep.closest)
    dmin, at = d.min(0) if len(d) else (torch.full(d.shape[1:], torch.inf), torch.zeros(d.shape[1:], dtype=torch.long))
    near_mask = (dmin < near_nm).triu(1)
    for _, i, j in ep.los_pairs:
        near_mask[i, j] = False
    near = [{"step": int(at[i, j]) + 1, "time_s": (int(at[i, j]) + 1) * ep.step_s, "aircraft": [i, j],
             "routes": [ep.route_name(i), ep.route_name(j)], "closest_nm": round(float(dmin[i, j]), 3)}
            for i, j in near_mask.nonzero().tolist()]
    return {"los": los, "near": sorted(near, key=lambda e: e["step"]), "near_nm": near_nm}
