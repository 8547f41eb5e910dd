"""Export one episode as a BlueSky scenario (.scn) that replays it in BlueSky's own interface.

The episode's commands are the simulator's own record (the `Simulator` protocol's `log`): BlueSky's is what
it was sent; the fast simulator, while recording, writes the same commands for the same events (creation
with waypoints at arrival, one SPD per aircraft per decision, hold = its current CAS, DEL when it leaves),
after the settings (performance model, 1 s steps, BlueSky's conflict detection with the 3 nm zone).
Load it in BlueSky with `IC path/to/file.scn`.
"""

from __future__ import annotations

import torch

from atc_torchrl.sim.scenario_file import write_scn


@torch.no_grad()
def record_episode(env, policy) -> tuple[list[tuple[float, str]], dict]:
    """Play one episode on `env` (num_envs = 1) -> (timed BlueSky commands, the episode's statistics)."""
    if env.num_envs != 1:
        raise ValueError("record_episode needs an environment with num_envs = 1")
    env.sim.recording = True
    td = env.reset()
    while not bool(td["done"]):
        td = env.step(policy(td))["next"]
    stats = {k: int(v) for k, v in td["stats"].items()}
    return list(env.sim.log), stats


def export_episode(env, policy, path, description: str = "") -> tuple[str, dict]:
    """Record one episode and write it as a .scn file -> (path written, the episode's statistics)."""
    log, stats = record_episode(env, policy)
    header = "\n".join(filter(None, [
        "atc-torchrl episode: load in BlueSky with IC <this file>",
        description,
        "episode statistics: " + ", ".join(f"{k} {v}" for k, v in stats.items()),
    ]))
    return str(write_scn(path, log, header)), stats
