"""One live sector flown by BlueSky with the plugin: the env on `LiveSim`, its slots, one decision at a time.

A slot holds the k-th aircraft that entered (as in the env); an aircraft enters at the first decision that
finds it in BlueSky on one of the sector's routes. One created at its route's start at the entry speed (as
our scenarios and `evaluate simulator=bluesky` create them) enters exactly as the env's aircraft enter
(distance 0, the entry TAS); one found further along, with what BlueSky reads. Slots double when full.
"""

from __future__ import annotations

from dataclasses import asdict

import torch

from atc_torchrl.envs import advisory as A
from atc_torchrl.envs.layout import STATE_KEYS, empty_state
from atc_torchrl.sim.base import DECELERATE, HOLD
from atc_torchrl.sim.dynamics import KT
from atc_torchrl.sim.scenario_file import slots_of

SLOTS = 30  # the first slot count (the env's default aircraft); doubled when full
AT_START_NM, AT_ENTRY_KT = 0.01, 1.0  # "created at its route's start at the entry speed"


class Episode:
    """The live sector (see the module doc): `decide(mode)` once per decision step."""

    def __init__(self, case: str, env_fields: dict | None, policy):
        from atc_torchrl.envs.config import EnvConfig

        fields = dict(env_fields) if env_fields is not None else asdict(EnvConfig())
        self.fields = {**fields, "case": case, "simulator": "bluesky", "compile": False, "sync_free": False}
        self.policy = policy
        self.steps = 0  # decisions made
        self.td = None  # the last observation with its actions: the next env.step's input
        self.sector = None  # the sector index of the first aircraft (an episode flies one sector)
        self.slot: dict[str, int] = {}  # callsign -> slot
        self.ignored: set[str] = set()  # aircraft whose flight plan follows none of the sector's routes
        self.actions = [0, 0, 0]  # advisories given to active aircraft: decelerate, hold, accelerate
        self.manoeuvres = 0  # runs of one non-hold advisory (as play() counts them)
        self.reso_tas: dict[str, float] = {}  # RESO D2MAVA: callsign -> advised TAS (m/s)
        self.env = self.sim = None
        self._build(SLOTS)

    def _build(self, m: int):
        """The env with m slots on a LiveSim; the episode so far (if any) in its first slots."""
        from atc_torchrl.airspace import SectorSet, resolve_case
        from atc_torchrl.bluesky_plugin.live import LiveSim
        from atc_torchrl.envs.atc_env import ATCEnv
        from atc_torchrl.envs.config import EnvConfig
        from atc_torchrl.sim.dynamics import make_dynamics

        cfg = EnvConfig.from_dict({**self.fields, "aircraft": m})
        sim = LiveSim(cfg, SectorSet(resolve_case(cfg.case)), make_dynamics(cfg.performance, **cfg.dynamics), m)
        env = ATCEnv(cfg, num_envs=1, sim=sim)
        st = empty_state(1, m, env.device)
        st["v"] = torch.full_like(st["v"], env.dynamics.tas_init)  # every slot's entry speed (_new_episodes)
        prev = torch.full((1, m), HOLD, dtype=torch.long)  # each slot's last advisory (the manoeuvre count)
        if self.env is not None:  # slots doubled: the state so far into the first n
            n, old = self.m, self.env.state
            for k in STATE_KEYS:
                st[k][(slice(None),) + tuple(slice(0, n) if d == n else slice(None) for d in old[k].shape[1:])] = old[k]
            prev[:, :n] = self.prev
            sim.commands.acids[:n] = self.sim.commands.acids
            sim.sector, sim.referee_pairs = self.sim.sector, self.sim.referee_pairs
            sim.tracked, sim._track_xy = self.sim.tracked, self.sim._track_xy
        env.state = st
        self.env, self.sim, self.m, self.step_s, self.prev = env, sim, m, cfg.step_s, prev

    @property
    def active(self) -> torch.Tensor:
        return self.env.state["entered"] & ~self.env.state["left"]

    # ----- one decision ------------------------------------------------------------------------------------
    def decide(self, mode: str):
        """Step over the interval BlueSky flew, enter the new aircraft, observe, advise (mode: controller.mode)."""
        import bluesky as bs

        traf = bs.traf
        if self.td is not None:
            present = set(traf.id)
            vanished = [k for k in slots_of(self.active) if self.sim.commands.acids[k] not in present]
            if vanished:  # deleted by someone else since the last decision: gone, neither safe nor a LOS
                self.env.state["left"][0, vanished] = True
            self.env.step(self.td)  # the env's step: LiveSim.advance reads the flight, who left is deleted
        self._enter(traf)
        obs = self.env.observe()
        active = obs.get(("agents", "mask"))
        if self.policy is not None and mode != "watch":
            action = self.policy(obs).get(("agents", "action"))
        else:
            action = torch.full_like(active, HOLD, dtype=torch.long)
        obs.set(("agents", "action"), action)
        self._count(action, active)
        st = self.env.state
        # the advisories the env's step will fly (the levers, envs/advisory.py; off: the policy's as given)
        flown, _, target = A.advise(self.env.cfg, self.env.dynamics, {k: st.get(k) for k in STATE_KEYS}, action,
                                    active)
        self.reso_tas = {}
        if mode == "advise":
            self.sim.advise(flown, active, target)  # the BlueSky backend's SPD commands
        elif mode == "reso":
            self.reso_tas = self._speeds(traf, flown, active, target)
        self.td = obs
        self.sim.begin_track(slots_of(active))
        self.steps += 1

    def _enter(self, traf):
        """The aircraft that appeared on the sector's routes since the last decision take the next slots."""
        from atc_torchrl.bluesky_plugin.live import match_route

        new = []
        for i, acid in enumerate(traf.id):
            if acid in self.slot or acid in self.ignored:
                continue
            g = match_route(self.env.sectors, traf, i, self.sector)
            if g is not None:
                new.append((acid, g))
                self.sector = int(self.env.sectors.route_sector[g]) if self.sector is None else self.sector
            elif len(traf.ap.route[i].wplat):  # a flight plan, but along none of our routes: never ours
                self.ignored.add(acid)
        if not new:
            return
        used = len(self.slot)
        if used + len(new) > self.m:
            self._build(max(2 * self.m, used + len(new)))
        st, sectors = self.env.state, self.env.sectors
        st["sector"][0] = self.sector
        self.sim.sector = sectors.sectors[self.sector]
        slots = list(range(used, used + len(new)))
        for k, (acid, _) in zip(slots, new):
            self.slot[acid] = k
            self.sim.commands.acids[k] = acid
        idx, route = torch.tensor(slots), torch.tensor([g for _, g in new])
        st["route"][0, idx] = route
        st["arrival"][0, idx] = st["t"][0]
        st["entered"][0, idx] = True
        st["pos"][0, idx] = sectors.locate(route, torch.zeros(len(slots)))  # the env's entry state
        s, v, acc, pos = self.sim.flown(st, slots)
        moved = (s[0, idx] > AT_START_NM) | ((v[0, idx] - self.env.dynamics.tas_init).abs() > AT_ENTRY_KT)
        if moved.any():  # found further along, or at another speed: what BlueSky reads
            sel = idx[moved]
            for key, val in (("s", s), ("v", v), ("acc", acc), ("pos", pos)):
                st[key][0, sel] = val[0, sel]

    def _count(self, action, active):
        """The advisories given and the manoeuvres (runs of one non-hold advisory), as play() counts them."""
        for i, n in enumerate(torch.bincount(action[active], minlength=3).tolist()):
            self.actions[i] += n
        self.manoeuvres += int((active & (action != HOLD) & (action != self.prev)).sum())
        self.prev = torch.where(active, action, HOLD)

    def _speeds(self, traf, action, active, target) -> dict:
        """RESO D2MAVA's speeds: the TAS each advisory commands (decelerate / accelerate: the target CAS at
        the aircraft's altitude, hold: its TAS now; a clearance: its target), m/s by callsign."""
        from bluesky.tools.aero import vcas2tas

        d, out = self.env.dynamics, {}
        for k in slots_of(active):
            acid = self.sim.commands.acids[k]
            i, a = traf.id2idx(acid), int(action[0, k])
            if target is not None:
                out[acid] = float(target[0, k]) * KT
            elif a == HOLD:
                out[acid] = float(traf.tas[i])
            else:
                cas = d.cas_decel_target_kt if a == DECELERATE else d.cas_accel_target_kt
                out[acid] = float(vcas2tas(cas * KT, traf.alt[i]))
        return out

    # ----- scores ------------------------------------------------------------------------------------------
    def over(self, bs) -> bool:
        """Every aircraft that entered has left and the scenario has nothing more to create."""
        return bool(self.slot) and not bool(self.active.any()) and not bs.stack.get_scendata()[0]

    def stats(self) -> dict:
        """The episode's statistics, as an evaluation's episodes.csv rows hold them (aircraft: those that
        entered), and the advisories' manoeuvres and counts (decelerate, hold, accelerate)."""
        s = {k: int(v) for k, v in self.env.observe().get("stats").items()}
        return {**s, "aircraft": len(self.slot), "speed_manoeuvres": self.manoeuvres, "actions": list(self.actions)}
