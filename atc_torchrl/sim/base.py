"""The simulator interface under the environment: the physics apart from the scenario (VMAS's split).

`ATCEnv` owns the scenario: which sector, when each aircraft enters on which route, the observation, the
reward and the statistics, all from one traffic state (a TensorDict [E], see `ATCEnv.state`). A simulator
flies that traffic. Two implement this protocol: `VectorSim` (batched kinematics in torch, the default) and
`BlueSkySim` (the BlueSky simulator, one episode per process). Adding a third (another simulator, a
different aircraft model) means implementing these methods and registering it in `SIMULATORS`
(atc_torchrl/envs/simulators.py).

State keys a simulator reads: sector [E], t [E] (decision steps), route, s (nm flown), v (TAS kt), pos
(local nm) and entered [E, M]. It returns the new s, v, acc (kt/s) and pos; the env writes them back.
"""

from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDict

DECELERATE, HOLD, ACCELERATE = 0, 1, 2  # the advisories (the action of every aircraft)


class Simulator(Protocol):
    name: str  # "vector" | "bluesky": the value of env.simulator
    batched: bool  # flies E > 1 episodes in one process (BlueSky: one simulator per process)
    compilable: bool  # `advance` is tensor-only: the env may torch.compile it with the separation code
    restorable: bool  # its whole state is the env's tensors, so a checkpoint can resume the same episodes
    stat_keys: tuple[str, ...]  # extra per-episode statistics it reports (`stats`), e.g. a referee's count
    recording: bool  # record this episode's commands as BlueSky stack commands (`log`), for export
    log: list[tuple[float, str]]  # (episode time s, command) of the current episode while recording

    def start(self, state: TensorDict, idx: torch.Tensor | None) -> None:
        """Episodes `idx` of `state` (None: all) were just drawn: start flying them (aircraft at t = 0)."""

    def advance(self, state: TensorDict, action: torch.Tensor, active: torch.Tensor, target=None):
        """Fly one decision interval with the advisories [E, M] -> (s, v, acc, pos) after it. target: each
        aircraft's target TAS [E, M] (kt), given only under env.advisory=clearance (a non-hold advisory then
        commands it, a hold none: the clearance stands); None: the advisories' own speeds."""

    def update(self, state: TensorDict, left: torch.Tensor, entering: torch.Tensor) -> None:
        """After a step: aircraft that left the sector [E, M] and those that enter it now [E, M]."""

    def stats(self) -> dict[str, torch.Tensor]:
        """The extra statistics (`stat_keys`) of the current episodes, [E] int64 each."""
