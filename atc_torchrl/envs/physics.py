"""The per-step physics of the environment as pure tensor functions: LOS, reward, departures, arrivals, done.

Each takes the traffic state's tensors (a dict of STATE_KEYS, see layout.py) and returns fresh tensors; none
reads the host or mutates its inputs, so the env's compiled step and observation graphs inline them whole.
Float masks (1.0 = True) where a compiled CPU kernel would otherwise load or store bools (separation.py).
"""

from __future__ import annotations

import torch

from atc_torchrl.envs.observation import qualify
from atc_torchrl.envs.separation import FAR, closest_approach, pair_valid, separation_compact, separation_reward
from atc_torchrl.sim.base import HOLD


def traffic(st: dict):
    """The active aircraft of a state (bool and float masks) and their positions, zero where inactive."""
    active = st["entered"] & ~st["left"]
    activef = active.to(torch.float32)
    return active, activef, st["pos"] * activef.unsqueeze(-1)


def separation(sectors, cfg, st: dict, s1, p1, active, activef, w: int, closest=None):
    """LOS detection and pair accounting for the step from st["pos"] to p1 (along-route s1): -> (each
    aircraft's closest distance d_close [E, M], FAR without one; its new LOS [E, M]; the distinct pairs
    that came under the minimum so far [E, M, M], float, i < j).

    continuous: every pair's closest approach within the step (over the active aircraft compacted to width
    w when w < M), or `closest` [E, M, M] where the simulator measured it on its own finer trajectory
    (BlueSky: its 1 s steps); instant_relevant (the authors'): the selected intruders at the decision
    instant only."""
    m = active.shape[-1]
    if cfg.los_mode == "continuous" and closest is not None:
        dpair = torch.where(pair_valid(activef) > 0, closest, FAR)
        under = (dpair < cfg.los_nm).to(dpair.dtype).triu(1)
        d_close, los_pairs = dpair.amin(-1), torch.maximum(st["los_pairs"], under)
    elif cfg.los_mode == "continuous" and w < m:  # few aircraft active: pairs of the active ones only
        d_close, los_pairs = separation_compact(st["pos"], p1, active, st["los_pairs"], cfg.los_nm, w)
    elif cfg.los_mode == "continuous":
        dpair = closest_approach(st["pos"], p1, activef)
        under = (dpair < cfg.los_nm).to(dpair.dtype).triu(1)
        d_close, los_pairs = dpair.amin(-1), torch.maximum(st["los_pairs"], under)
    else:
        q, dist, _, _, _ = qualify(sectors, st["route"], s1, p1, activef, cfg.selection)
        d_sel = torch.where(q > 0, dist, FAR)
        under = (d_sel < cfg.los_nm).float()
        los_pairs = torch.maximum(st["los_pairs"], torch.maximum(under, under.transpose(-1, -2)).triu(1))
        d_close = d_sel.amin(-1)
    los_now = active & (d_close < cfg.los_nm)
    return d_close, los_now, los_pairs


def step_reward(d_close, active, action, los_nm: float, r, prev=None):
    """R(s) + R(a) of the step for the active aircraft (0 elsewhere), r: RewardConfig -> (reward [E, M],
    changed [E, M]: the aircraft whose action was a speed change). r.change_psi (off at 0): minus that for
    each manoeuvre's onset, a non-hold action other than the aircraft's previous one `prev` [E, M] (a
    return to hold is free: it ends the manoeuvre, as a controller's "reduce to X" implies)."""
    changed = active & (action != HOLD)
    reward = separation_reward(d_close, los_nm, r.alpha, r.delta, r.radius_nm) - r.psi * changed
    if r.change_psi:
        reward = reward - r.change_psi * (changed & (action != prev))
    return torch.where(active, reward, 0.0), changed


def traffic_update(sectors, cfg, st: dict, flown, active, los_now, changed, los_pairs, tas_entry: float):
    """The state after the step (flown = the simulator's new s, v, acc, pos): LOS marks, departures (the goal
    reached, or a LOS with on_los=remove), the next arrivals at their route's start, the metric accumulators
    (metrics) -> (new state tensors, left_now [E, M], entering [E, M])."""
    s1, v1, acc1, p1 = flown
    los = st["los"] | los_now
    reached = active & (s1 >= sectors.length[st["route"]] - cfg.goal_radius_nm)
    left_now = reached | (los_now if cfg.on_los == "remove" else torch.zeros_like(reached))
    t = st["t"] + 1
    entering = ~st["entered"] & (st["arrival"] == t.unsqueeze(-1))
    entered = st["entered"] | entering
    start = sectors.locate(st["route"], torch.zeros_like(s1))
    left = st["left"] | left_now
    new = dict(
        t=t, s=s1, v=v1, acc=acc1, pos=torch.where(entering.unsqueeze(-1), start, p1), entered=entered,
        left=left, los=los, success=st["success"] | (reached & ~los), los_pairs=los_pairs,
        speed_changes=st["speed_changes"] + changed.sum(-1),
        **metrics(cfg.step_s, st, t, s1, v1, active, left_now, tas_entry),
    )
    return new, left_now, entering


def metrics(step_s: float, st: dict, t, s1, v1, active, left_now, tas_entry: float) -> dict:
    """The controller's metric accumulators after the step (nothing else reads them): each aircraft leaving
    now adds its delay, time flown ((t - arrival) steps) minus its distance flown at the entry speed, rounded
    to 0.1 s (always-hold at a constant entry speed: exactly 0); every active aircraft adds |TAS change| (kt)."""
    delay = (t.unsqueeze(-1) - st["arrival"]).float() * step_s - s1 * (3600.0 / tas_entry)
    delay_ds = torch.where(left_now, torch.round(delay * 10.0), 0.0).sum(-1).long()
    dv = torch.where(active, (v1 - st["v"]).abs(), 0.0).sum(-1)
    return dict(delay_ds=st["delay_ds"] + delay_ds, tas_change=st["tas_change"] + dv)


def episode_end(entered, left, t, max_steps: int):
    """-> (episode_done [E, 1]: every aircraft has entered and left; truncated [E, 1]: still flying at
    max_steps, a safety net the minimum speed keeps out of reach)."""
    episode_done = (entered & left).all(-1, keepdim=True)
    truncated = (t >= max_steps).unsqueeze(-1) & ~episode_done
    return episode_done, truncated


def step(sectors, cfg, max_steps: int, st: dict, action, active, activef, flown, w: int, tas_entry: float,
         closest=None):
    """Everything of a decision step after the simulator flew it (flown: its new s, v, acc, pos; tas_entry:
    the TAS aircraft enter at, kt; closest: the simulator's own pairwise closest approach, or None) -> (the
    new state tensors, the step's extras: reward [E, M, 1], left_now, entering, done and truncated [E, 1])."""
    d_close, los_now, los_pairs = separation(sectors, cfg, st, flown[0], flown[3], active, activef, w, closest)
    reward, changed = step_reward(d_close, active, action, cfg.los_nm, cfg.reward, st.get("prev_action"))
    new, left_now, entering = traffic_update(sectors, cfg, st, flown, active, los_now, changed, los_pairs,
                                             tas_entry)
    episode_done, truncated = episode_end(new["entered"], new["left"], new["t"], max_steps)
    extra = dict(reward=reward.unsqueeze(-1), left_now=left_now, entering=entering, done=episode_done | truncated,
                 truncated=truncated)
    return new, extra


def intruder_overflow(st: dict, count, k: int, count_overflow):
    """Candidates past the K intruder slots -> (the episodes' overflow count so far, adding this observation's
    where count_overflow [n] marks it new; over [n, M]: the ownships with more than K candidates)."""
    over = count > k
    overflow = st["intruder_overflow"] + (count - k).clamp(min=0).sum(-1).long() * count_overflow
    return overflow, over


def done_flags(left, episode_done, truncated) -> dict:
    """The done flags of an observation. An aircraft is done from the step it leaves; a truncated episode
    ends every slot (no bootstrapping into the next episode), but only a departure is terminal."""
    agent_term = left.unsqueeze(-1).clone()
    return dict(agent_done=agent_term | truncated.unsqueeze(-1), agent_term=agent_term, done=episode_done.clone(),
                terminated=episode_done & ~truncated, truncated=truncated.clone())


def episode_stats(st: dict, overflow) -> dict:
    """The per-episode statistics of STAT_KEYS (layout.py) of the state `st` [n]."""
    n, m = st["entered"].shape
    return dict(
        score=st["success"].sum(-1), los_aircraft=st["los"].sum(-1), los_pairs=st["los_pairs"].sum((-1, -2)).long(),
        speed_changes=st["speed_changes"].clone(), aircraft=torch.full((n,), m, dtype=torch.long, device=st["s"].device),
        intruder_overflow=overflow.clone(), steps=st["t"].clone(), sector=st["sector"].clone(),
        departed=st["left"].sum(-1), delay_ds=st["delay_ds"].clone(),
        tas_change_dkt=torch.round(st["tas_change"] * 10.0).long(),
    )
