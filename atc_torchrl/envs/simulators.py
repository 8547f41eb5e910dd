"""The registry of simulators (env.simulator): name -> constructor of a `Simulator` (atc_torchrl/sim/base.py).

A new simulator is one entry here: env.simulator accepts the names of SIMULATORS (envs/config.py reads them).
BlueSky is imported only when asked for (it is an optional extra).
"""

from __future__ import annotations

from atc_torchrl.sim.base import Simulator


def _vector(cfg, sectors, dynamics, num_envs: int) -> Simulator:
    from atc_torchrl.sim.vector import VectorSim

    return VectorSim(sectors, dynamics, cfg.step_s, cfg.aircraft, cfg.bluesky.dt_s, cfg.los_nm)


def _bluesky(cfg, sectors, dynamics, num_envs: int) -> Simulator:
    from atc_torchrl.sim.bluesky import BlueSkySim

    return BlueSkySim(
        sectors, dynamics, cfg.step_s, cfg.aircraft, performance=cfg.performance, sub_dt=cfg.bluesky.dt_s,
        cd_zone_nm=cfg.los_nm, workdir=cfg.bluesky.workdir, num_envs=num_envs, dynamics_overrides=cfg.dynamics,
        resolution=cfg.bluesky.resolution,
    )


SIMULATORS = {"vector": _vector, "bluesky": _bluesky}


def make_simulator(cfg, sectors, dynamics, num_envs: int) -> Simulator:
    """The simulator env.simulator names, for `num_envs` episodes of these sectors."""
    return SIMULATORS[cfg.simulator](cfg, sectors, dynamics, num_envs)
