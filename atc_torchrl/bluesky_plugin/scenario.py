"""Scenario files of our episodes for the plugin: the traffic of an evaluation's episodes, flown by BlueSky with
the ATCTORCHRL plugin giving the advisories.

Episode i of a file set is episode i of `python -m atc_torchrl evaluate checkpoint=POLICY simulator=bluesky
mode=greedy` (the same env seed, derive_seed(seed, "eval"), and arrival draws): the simulator settings the
BlueSky backend sends (sim/scenario_file.py), the plugin's commands, and each aircraft's CRE and waypoints at
its arrival step. Nothing else: the advisories, and the DEL of each aircraft that reaches its goal or loses
separation, are the plugin's, as they are the backend's in the evaluation.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from atc_torchrl.sim.scenario_file import Commands, setup_commands, write_scn

PLUGIN_COMMANDS = ("PLUGIN ATCTORCHRL", "ATCTORCHRL POLICY {policy}", "ATCTORCHRL SECTOR {case}")


def policy_env(policy: str, case: str | None = None, seed: int | None = None, **env) -> tuple[dict, int]:
    """The env fields `evaluate checkpoint=policy` plays in (its training env; `case`, `env` on top) and its
    seed (the run's, as evaluate takes it)."""
    from atc_torchrl.bluesky_plugin.controller import resolve_path
    from atc_torchrl.interop.policy import load_network

    path = resolve_path(policy)
    _, train_cfg = load_network(path)
    fields = {**asdict(train_cfg.env), **env}
    if case is not None:
        fields["case"] = case
    return fields, train_cfg.seed if seed is None else seed


@torch.no_grad()
def write_episodes(policy: str, out_dir, episodes: int = 1, case: str | None = None, seed: int | None = None,
                   stream: str = "eval", **env) -> list[Path]:
    """Write `episodes` scenario files <out_dir>/<stem>_epNN.scn -> their paths (see the module doc)."""
    from atc_torchrl import make_env
    from atc_torchrl.utils.seeding import derive_seed

    fields, seed = policy_env(policy, case, seed, **env)
    env_seed = derive_seed(seed, stream)
    draw = make_env(num_envs=1, seed=env_seed, **{**fields, "simulator": "vector", "compile": False})
    commands = Commands(draw.sectors, draw.dynamics, draw.m)
    stem = f"{Path(str(fields['case'])).stem}_{Path(policy).stem}"
    settings = setup_commands(fields["performance"], fields["bluesky"]["dt_s"], fields["los_nm"])
    plugin = [c.format(policy=policy, case=fields["case"]) for c in PLUGIN_COMMANDS]
    paths = []
    for i in range(episodes):
        draw.reset()  # the stream's next episode, as play() draws them one after another
        st = draw.state
        log = [(0.0, c) for c in settings + plugin]
        for k in range(draw.m):
            t = float(st["arrival"][0, k]) * draw.cfg.step_s
            log += [(t, c) for c in commands.create(st, [k])]
        header = "\n".join([
            f"atc-torchrl episode {i} of `python -m atc_torchrl evaluate checkpoint={policy} simulator=bluesky "
            f"mode=greedy` (case {fields['case']}, {draw.m} aircraft, env.traffic={fields['traffic']}, stream "
            f"{stream!r}, env seed {env_seed})",
            "flown by BlueSky with the ATCTORCHRL plugin's advisories; load it in BlueSky with IC <this file>,",
            "or headless: python -m atc_torchrl.bluesky_plugin run <this file>",
        ])
        paths.append(write_scn(Path(out_dir) / f"{stem}_ep{i:02d}.scn", log, header))
    return paths
