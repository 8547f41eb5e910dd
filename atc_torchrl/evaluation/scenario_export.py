"""Export one episode as a BlueSky scenario (.scn) that replays it in BlueSky's own interface.

The BlueSky backend's log is the commands it actually sent. The fast backend's episode is turned into the
same commands from its state: aircraft creation with waypoints at arrival, one SPD per aircraft per decision
(hold: its current CAS), DEL when it leaves; plus the settings (performance model, 1 s steps, BlueSky's
conflict detection with the 3 nm zone). Load it in BlueSky with `IC path/to/file.scn`.
"""

from __future__ import annotations

import torch

from atc_torchrl.sim.scenario_file import advisories, creation, departures, setup_commands, write_scn


def _slots(mask: torch.Tensor) -> list[int]:
    return mask[0].nonzero().squeeze(-1).tolist()


@torch.no_grad()
def record_episode(env, policy) -> tuple[list[tuple[float, str]], dict]:
    """Play one episode on `env` (num_envs = 1) -> (timed BlueSky commands, the episode's statistics)."""
    from atc_torchrl.envs.bluesky_env import BlueSkyEnv

    if env.num_envs != 1:
        raise ValueError("record_episode needs an environment with num_envs = 1")
    blue = isinstance(env, BlueSkyEnv)
    td = env.reset()
    cfg, dyn = env.cfg, env.dynamics
    log = [] if blue else [(0.0, c) for c in setup_commands(cfg.performance, cfg.bluesky.dt_s, cfg.los_nm)]
    if not blue:
        log += [(0.0, c) for c in creation(env, _slots(env.state["entered"]))]
    while not bool(td["done"]):
        td = policy(td)
        st = env.state
        t = float(st["t"][0]) * cfg.step_s
        before = {k: st[k].clone() for k in ("entered", "left")}
        if not blue:
            slots = _slots(env.active)
            actions = td["agents", "action"][0, slots].tolist()
            cas_now = [dyn.cas(v) for v in st["v"][0, slots].tolist()]
            log += [(t, c) for c in advisories(env, slots, actions, cas_now)]
        td = env.step(td)["next"]
        if not blue:
            st = env.state
            t1 = t + cfg.step_s
            log += [(t1, c) for c in departures(env, _slots(st["left"] & ~before["left"]))]
            log += [(t1, c) for c in creation(env, _slots(st["entered"] & ~before["entered"]))]
    stats = {k: int(v) for k, v in td["stats"].items()}
    return (list(env.sim.log) if blue else log), stats


def export_episode(env, policy, path, description: str = "") -> tuple[str, dict]:
    """Record one episode and write it as a .scn file -> (path written, the episode's statistics)."""
    log, stats = record_episode(env, policy)
    header = "\n".join(filter(None, [
        "atc-torchrl episode: load in BlueSky with IC <this file>",
        description,
        "episode statistics: " + ", ".join(f"{k} {v}" for k, v in stats.items()),
    ]))
    return str(write_scn(path, log, header)), stats
