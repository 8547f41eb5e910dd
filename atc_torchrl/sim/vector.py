"""The fast backend: batched A320 speed kinematics along fixed routes, E episodes x M aircraft at once.

One call advances every aircraft of every episode by one decision interval with tensor operations only.
The speed change is integrated exactly (constant rate until the target, then constant speed), so the
distance flown does not depend on an inner time step.
"""

from __future__ import annotations

import torch

from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD
from atc_torchrl.sim.dynamics import KT, Dynamics
from atc_torchrl.sim.scenario_file import Commands, setup_commands, slots_of, speed_command


class VectorKinematics:
    def __init__(self, dynamics: Dynamics, step_s: float, substep_s: float = 1.0):
        self.dt, self.substep = float(step_s), float(substep_s)
        self.tas_min, self.tas_max = dynamics.tas_min, dynamics.tas_max
        self.tas_dec = max(dynamics.tas(dynamics.cas_decel_target_kt), self.tas_min)
        self.tas_acc = min(dynamics.tas(dynamics.cas_accel_target_kt), self.tas_max)
        self.accel, self.decel = dynamics.accel_kts, dynamics.decel_kts
        self.profile = None
        if dynamics.rate_profile:  # TAS kt -> rate kt/s
            pts = torch.tensor(dynamics.rate_profile, dtype=torch.float32)
            self.profile = (pts[:, 0].contiguous(), pts[:, 1] / KT)

    def advance(self, s: torch.Tensor, v: torch.Tensor, action: torch.Tensor, active: torch.Tensor, target=None):
        """Distance flown (nm), TAS (kt) and acceleration (kt/s) after one step; inactive slots are unchanged.

        Hold re-commands the current speed (BlueSky: the current CAS), so the aircraft stops changing speed.
        target: each aircraft's target TAS [E, M] instead (env.advisory=clearance), flown to at the same rates.
        """
        if target is None:
            target = torch.where(action == DECELERATE, self.tas_dec, torch.where(action == ACCELERATE, self.tas_acc, v))
        if self.profile is not None:
            s1, v1, acc = self._integrate_profile(s, v, target)
            return torch.where(active, s1, s), torch.where(active, v1, v), torch.where(active, acc, 0.0)
        dv = target - v
        rate = torch.where(dv > 0, self.accel, self.decel)
        t_reach = (dv.abs() / rate).clamp(max=self.dt)  # time spent changing speed within the step
        sign = dv.sign()
        v1 = torch.where(t_reach < self.dt, target, v + sign * rate * self.dt)  # exact target, no drift
        ds = (v * t_reach + 0.5 * sign * rate * t_reach * t_reach + v1 * (self.dt - t_reach)) / 3600.0
        acc = torch.where(t_reach < self.dt, 0.0, sign * rate)
        return (
            torch.where(active, s + ds, s),
            torch.where(active, v1, v),
            torch.where(active, acc, torch.zeros_like(acc)),
        )

    def _integrate_profile(self, s, v, target):
        """Speed-dependent rate: BlueSky's own scheme in substeps (speed first, then position at the new
        speed; the last substep lands on the target), so the two backends integrate the same way."""
        xp, fp = self.profile
        h, acc = self.substep, torch.zeros_like(v)
        for _ in range(round(self.dt / h)):
            i = torch.searchsorted(xp, v.contiguous()).clamp(1, xp.numel() - 1)
            w = ((v - xp[i - 1]) / (xp[i] - xp[i - 1])).clamp(0.0, 1.0)
            rate = fp[i - 1] + w * (fp[i] - fp[i - 1])
            dv = target - v
            need = dv.abs() > rate * h
            acc = torch.where(need, dv.sign() * rate, 0.0)
            v = torch.where(need, v + acc * h, target)
            s = s + v * (h / 3600.0)
        return s, v, acc


class VectorSim:
    """The fast simulator (the `Simulator` protocol of sim/base.py): the state is the env's tensors.

    Flying is `VectorKinematics` plus the position along the route; nothing else to keep in sync. While
    `recording` (one episode, E = 1), the events are also written as the BlueSky commands that replay them.
    """

    name, batched, compilable, restorable, stat_keys = "vector", True, True, True, ()

    def __init__(self, sectors, dynamics: Dynamics, step_s: float, aircraft: int, bluesky_dt_s: float = 1.0,
                 los_nm: float = 3.0):
        self.sectors, self.dynamics, self.step_s = sectors, dynamics, float(step_s)
        self.kinematics = VectorKinematics(dynamics, step_s)
        self.commands = Commands(sectors, dynamics, aircraft)
        self._setup = setup_commands(dynamics.name, bluesky_dt_s, los_nm)
        self.recording, self.log = False, []

    def start(self, state, idx):
        if self.recording:
            self._check_one(state)
            self.log = [(0.0, c) for c in self._setup + self.commands.create(state, slots_of(state["entered"]))]

    def advance(self, state, action, active, target=None):
        if self.recording and target is not None:  # clearances: a SPD to the new target, none for hold
            t = float(state["t"][0]) * self.step_s
            self.log += [(t, c) for c in clearance_commands(self.commands, slots_of(active & (action != HOLD)), target)]
        elif self.recording:  # the advisories as commands, before flying: hold re-commands the current CAS
            slots = slots_of(active)
            t = float(state["t"][0]) * self.step_s
            cas = [self.dynamics.cas(v) for v in state["v"][0, slots].tolist()]
            self.log += [(t, c) for c in self.commands.advise(slots, action[0, slots].tolist(), cas)]
        s1, v1, acc1 = self.kinematics.advance(state["s"], state["v"], action, active, target)
        return s1, v1, acc1, self.sectors.locate(state["route"], s1)

    def update(self, state, left, entering):
        if self.recording:
            t = float(state["t"][0]) * self.step_s
            self.log += [(t, c) for c in self.commands.delete(slots_of(left)) + self.commands.create(state, slots_of(entering))]

    def stats(self):
        return {}

    @staticmethod
    def _check_one(state):
        if state.batch_size[0] != 1:
            raise ValueError("recording commands needs an environment with num_envs = 1")


def clearance_commands(commands: Commands, slots, target) -> list[str]:
    """env.advisory=clearance, one episode: a SPD to each of these slots' target TAS [1, M] (as CAS), the
    commands BlueSky is sent and the fast simulator records (hold sends none: the clearance stands)."""
    cas = [commands.dynamics.cas(v) for v in target[0, slots].tolist()]
    return [speed_command(commands.acids[k], c) for k, c in zip(slots, cas)]
