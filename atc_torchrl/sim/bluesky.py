"""The boundary with the BlueSky simulator (bluesky-simulator 1.1.1): headless, in-process, SI units inside.

BlueSky keeps its state at module level, so there is one simulator per process: `BlueSkySim` objects share it,
and the one that last called `clear()` owns it (an env whose simulator was taken over gets a clear error
instead of silently flying someone else's traffic). Parallelism comes from collector worker processes.

Everything is sent as BlueSky stack commands (CRE, ADDWPT, LNAV, SPD, DEL), so the command log of an episode
is a scenario file that replays it in BlueSky's own interface (see `atc_torchrl.sim.scenario_file`).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import warnings
from pathlib import Path

import numpy as np

import torch

from atc_torchrl.airspace.geo import aeqd_forward
from atc_torchrl.errors import ConfigError, SimulatorError
from atc_torchrl.sim.base import HOLD
from atc_torchrl.sim.dynamics import KT
from atc_torchrl.sim.scenario_file import PERF_MODELS, Commands, setup_commands, slots_of
from atc_torchrl.sim.vector import clearance_commands

FAR = 1e9  # no such pair (the env's separation.FAR: sim/ is imported by envs/, not the other way)

INSTALL_HINT = 'BlueSky is not installed: pip install -e ".[bluesky]" (bluesky-simulator==1.1.1)'


# Dynamics constants that are commands, not performance: the rest (rates, envelope) is BlueSky's own model.
COMMANDED = ("altitude_ft", "cas_init_kt", "cas_decel_target_kt", "cas_accel_target_kt")
REFEREE_KEYS = ("bluesky_los_pairs", "bluesky_los_aircraft")
# The speed changes BlueSky commanded (its selected speed, MVP's included), counted as the env counts advisories:
# a step in which an aircraft's commanded TAS differed from its TAS = a speed change, a run of them one way =
# a manoeuvre (evaluation/rollout.py). The evaluation reports them as MVP's speed changes (policy=mvp).
COMMANDED_KEYS = ("bluesky_speed_changes", "bluesky_speed_manoeuvres")
COMMANDED_TOL_KT = 0.1  # a commanded TAS this close to the TAS is holding (hold's SPD rounds to 1e-4 kt)
RESOLUTIONS = ("none", "mvp_speed")  # env.bluesky.resolution (atc_torchrl/envs/config.py)
# resolution = "mvp_speed": BlueSky's MVP on its CD's conflicts (the referee's zone, los_nm), speed only.
# RFACH (MVP aims for this x the zone) and DTLOOK (look-ahead): BlueSky's defaults, stated so that a scenario
# file replays them whatever the replaying BlueSky's settings.
MVP_RFACH, MVP_DTLOOK_S = 1.01, 300.0
MVP_COMMANDS = ("RESO MVP", "RMETHV OFF", "RMETHH SPD", f"RFACH {MVP_RFACH:g}", f"DTLOOK {MVP_DTLOOK_S:g}")


class BlueSkyError(SimulatorError):
    """BlueSky refused a command or lost an aircraft."""


def default_workdir() -> Path:
    """BlueSky's work directory (settings, navdata cache): shared by every process of this user."""
    env = os.environ.get("ATC_BLUESKY_WORKDIR")
    return Path(env) if env else Path.home() / ".cache" / "atc_torchrl" / "bluesky"


_STATE = {"bs": None, "owner": None, "echo": []}


def _bluesky(workdir: Path | None = None):
    """The initialised `bluesky` module of this process (the first call takes seconds: BlueSky's own init)."""
    if _STATE["bs"] is not None:
        return _STATE["bs"]
    # BlueSky prints its load messages: they go to stderr (stdout carries results).
    with contextlib.redirect_stdout(sys.stderr):
        try:
            import bluesky as bs  # only this before init: submodules pick e.g. compiled geo from its settings
        except ImportError as exc:
            raise ConfigError(f"env.backend = 'bluesky': {INSTALL_HINT} ({exc})") from None
        # BlueSky's CD builds numpy matrices every step: silence numpy's PendingDeprecationWarning about them.
        warnings.filterwarnings("ignore", category=PendingDeprecationWarning, module=r"numpy\.matrixlib")
        workdir = Path(workdir or default_workdir())
        workdir.mkdir(parents=True, exist_ok=True)
        # Worker processes start together: one at a time builds the navdata cache, the others then read it.
        with open(workdir / ".init.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                bs.init(mode="sim", detached=True, workdir=str(workdir))
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
        import bluesky.stack.simstack as simstack

    # Command replies come back through simstack.echo: capture them so a refused command raises.
    def echo(text="", flags=0, to_group=b""):
        _STATE["echo"].append((text, flags))

    simstack.echo = echo
    _STATE["bs"] = bs
    return bs


def attach(owner) -> None:
    """Make `owner` (a BlueSkySim) fly the BlueSky already running in this process, as the BlueSky plugin
    does inside BlueSky's own loop (atc_torchrl/bluesky_plugin): no init, no echo capture, no traffic cleared."""
    import bluesky as bs

    if _STATE["bs"] is None:
        _STATE["bs"] = bs
    _STATE["owner"] = owner


class BlueSkySim:
    """BlueSky flies the traffic (the `Simulator` protocol of sim/base.py), one episode per process.

    Every decision step each active aircraft gets a SPD command (decelerate / accelerate: the target CAS;
    hold: its current CAS, as in the authors' code); BlueSky flies step_s seconds with its own performance
    model and LNAV, and the traffic is read back (position projected into the sector frame and onto the
    route, TAS, acceleration). BlueSky's own conflict detection, with a zone of the env's los_nm, referees
    the episode beside the project's count (stats "bluesky_los_pairs" / "bluesky_los_aircraft").
    The Python loops over aircraft here are BlueSky's interface (one stack command per aircraft), not ours.

    resolution="mvp_speed" turns BlueSky's MVP conflict resolution on (speed changes only, MVP_COMMANDS)
    and sends no SPD for hold, so a held aircraft flies its last commanded speed with MVP's corrections
    (re-commanding the current CAS would freeze whatever MVP had set); BlueSky's own speed reference,
    always-hold with it, is the evaluation CLI's policy=mvp. Under env.advisory=clearance a decelerate /
    accelerate commands the aircraft's new target speed and hold sends nothing (docs/advisories.md).
    """

    name, batched, compilable, restorable = "bluesky", False, False, False
    stat_keys = REFEREE_KEYS + COMMANDED_KEYS
    recording = True  # the log is what BlueSky was sent: always kept

    def __init__(self, sectors=None, dynamics=None, step_s: float = 12.0, aircraft: int = 1, *,
                 performance: str = "legacy", sub_dt: float = 1.0, cd_zone_nm: float = 3.0, workdir=None,
                 num_envs: int = 1, dynamics_overrides=(), resolution: str = "none"):
        if num_envs != 1:
            raise ConfigError(
                f"num_envs = {num_envs}: env.simulator = 'bluesky' flies one episode per process (BlueSky is one "
                "simulator per process); use num_envs=1 and parallel worker processes (collector.workers)"
            )
        performance_fields = sorted(set(dynamics_overrides) - set(COMMANDED))
        if performance_fields:
            raise ConfigError(
                f"env.dynamics overrides {performance_fields}: with env.simulator = 'bluesky' rates and envelope "
                f"come from BlueSky's {performance} model; only {list(COMMANDED)} can be set"
            )
        if resolution not in RESOLUTIONS:
            raise ConfigError(f"env.bluesky.resolution = {resolution!r}: choose one of {RESOLUTIONS}")
        if performance not in PERF_MODELS:
            raise ConfigError(f"env.performance = {performance!r}: BlueSky offers {sorted(PERF_MODELS)}")
        self.bs = _bluesky(workdir)
        self.performance, self.sub_dt, self.cd_zone_nm = performance, float(sub_dt), float(cd_zone_nm)
        self.resolution = resolution
        self.sectors, self.step_s = sectors, float(step_s)
        self.commands = Commands(sectors, dynamics, aircraft) if sectors is not None else None
        self.log: list[tuple[float, str]] = []  # (episode time s, command): the episode as a scenario
        self.referee_pairs: set[frozenset] = set()  # distinct pairs BlueSky's own CD saw in LOS
        self.t = 0.0
        self.sector = sectors.sectors[0] if sectors is not None else None
        # commanded speed changes: each slot's direction at the last step (-1, 0 hold, +1), the counts
        self.direction, self.commanded = np.zeros(aircraft, np.int8), [0, 0]
        self._track_xy, self.closest_nm = [], None  # the last step's positions each BlueSky step; pairs' minimum

    # ----- the Simulator protocol ----------------------------------------------------------------------
    def start(self, state, idx):
        """E = 1: a new episode replaces the old one; BlueSky keeps running, only the traffic is cleared."""
        self.sector = self.sectors.sectors[int(state["sector"][0])]
        self.clear()
        self._create(state, state["entered"])

    def advance(self, state, action, active, target=None):
        slots = slots_of(active)
        self.advise(action, active, target)
        self._count_commanded(slots, self.fly(self.step_s, track=[self.commands.acids[k] for k in slots]))
        self.closest_nm = self._closest(slots, state["pos"].shape[1])
        return self.flown(state, slots)

    def advise(self, action, active, target=None):
        """Send the step's SPD commands for the advisories [1, M] of the `active` slots (the BlueSky plugin,
        atc_torchrl/bluesky_plugin, sends its advisories through this too)."""
        # mvp_speed: a held aircraft gets no SPD, which would override the speed MVP gave it
        every = self.resolution == "none" and target is None
        advised = slots_of(active if every else active & (action != HOLD))
        if advised and target is not None:  # env.advisory=clearance: a SPD to the new target (TAS -> CAS)
            self.run(clearance_commands(self.commands, advised, target))
        elif advised:
            cas_now = self.read([self.commands.acids[k] for k in advised])["cas"].tolist()
            self.run(self.commands.advise(advised, action[0, advised].tolist(), cas_now))

    def flown(self, state, slots):
        """(s, v, acc, pos) of `state` with the `slots` read from BlueSky's traffic: the position projected
        into the sector frame and onto the route, TAS, acceleration."""
        ids = [self.commands.acids[k] for k in slots]
        s, v, pos = state["s"], state["v"], state["pos"]
        s1, v1, acc1, p1 = s.clone(), v.clone(), torch.zeros_like(v), pos.clone()
        if ids:
            r = self.read(ids)
            xy = torch.as_tensor(aeqd_forward(r["lat"], r["lon"], self.sector.center), dtype=torch.float32)
            s1[0, slots] = self.sectors.project(state["route"][0, slots], xy)
            v1[0, slots] = torch.as_tensor(r["tas"], dtype=torch.float32)
            acc1[0, slots] = torch.as_tensor(r["acc"], dtype=torch.float32)
            p1[0, slots] = xy
        return s1, v1, acc1, p1

    def update(self, state, left, entering):
        gone = slots_of(left)
        if gone:
            self.run(self.commands.delete(gone))
        self._create(state, entering)

    def stats(self):
        pairs = self.referee_pairs
        return {"bluesky_los_pairs": torch.tensor([len(pairs)]),
                "bluesky_los_aircraft": torch.tensor([len(set().union(*pairs))]),
                "bluesky_speed_changes": torch.tensor([self.commanded[0]]),
                "bluesky_speed_manoeuvres": torch.tensor([self.commanded[1]])}

    def _closest(self, slots, m: int) -> torch.Tensor:
        """Every pair's closest approach over the step [1, M, M] (nm; FAR where a slot is not active), from
        BlueSky's own positions at each of its steps (straight between them): the env's LOS check uses it
        instead of a straight line between the decision instants, which MVP's speed changes within the step
        bend by up to ~10 m (docs/bluesky.md, "Two LOS counts")."""
        out = torch.full((1, m, m), FAR)
        if len(slots) > 1:
            xy = np.stack(self._track_xy)  # [steps + 1, n, 2]
            d0 = xy[:-1, :, None] - xy[:-1, None]  # [steps, n, n, 2]: the relative position at each step's start
            dd = (xy[1:, :, None] - xy[1:, None]) - d0
            f = np.clip(-(d0 * dd).sum(-1) / np.maximum((dd * dd).sum(-1), 1e-12), 0.0, 1.0)
            d = np.linalg.norm(d0 + f[..., None] * dd, axis=-1).min(0)
            np.fill_diagonal(d, FAR)
            idx = torch.as_tensor(slots)
            out[0, idx.unsqueeze(-1), idx] = torch.as_tensor(d, dtype=torch.float32)
        return out

    def _count_commanded(self, slots, direction):
        """This step's commanded direction of the aircraft in `slots` -> the speed change and manoeuvre counts."""
        if not slots:
            return
        prev = self.direction[slots]
        self.commanded[0] += int((direction != 0).sum())
        self.commanded[1] += int(((direction != 0) & (direction != prev)).sum())
        self.direction[slots] = direction

    def describe(self) -> str:
        return f"sector {self.sector.name}" if self.sector is not None else ""

    def _create(self, state, slots_mask):
        cmds = self.commands.create(state, slots_of(slots_mask))
        if cmds:
            self.run(cmds)

    # ----- the BlueSky boundary ------------------------------------------------------------------------

    def run(self, commands: list[str], record: bool = True):
        """Send stack commands now; a refused one raises BlueSkyError with BlueSky's reply."""
        bs = self.bs
        self._check_owner()
        _STATE["echo"].clear()
        for c in commands:
            bs.stack.stack(c)
        bs.stack.process()
        errors = [text for text, flags in _STATE["echo"] if flags != bs.BS_OK]
        if errors:
            raise BlueSkyError(f"BlueSky refused a command: {errors[0].strip()}")
        if record:
            self.log.extend((self.t, c) for c in commands)

    def clear(self):
        """Start a new episode: take the simulator, delete every aircraft, reset CD's records. No re-init."""
        bs = self.bs
        _STATE["owner"] = self
        if bs.traf.ntraf:
            bs.traf.delete(np.arange(bs.traf.ntraf))
        bs.traf.cd.clearconfdb()
        bs.traf.cd.lospairs_all.clear()
        bs.traf.cd.confpairs_all.clear()
        if bs.traf.ntraf:
            raise BlueSkyError(f"{bs.traf.ntraf} aircraft survived the episode reset")
        self.log, self.referee_pairs, self.t = [], set(), 0.0
        self.direction[:], self.commanded = 0, [0, 0]
        setup = setup_commands(self.performance, self.sub_dt, self.cd_zone_nm)  # resolution off
        self.run(setup + list(MVP_COMMANDS) if self.resolution == "mvp_speed" else setup)

    def _check_owner(self):
        if _STATE["owner"] is not self:
            raise BlueSkyError(
                "another BlueSky environment in this process reset the simulator (BlueSky is one simulator per "
                "process): use one bluesky env per process, e.g. one per collector worker"
            )

    def fly(self, seconds: float, track=()):
        """Fly `seconds` of simulated time in BlueSky steps of sub_dt; collect the LOS pairs its CD reports.
        -> the commanded direction of the aircraft `track` (ids) over the interval, int8 [len(track)]: -1 / +1
        where BlueSky's commanded TAS (autopilot or resolution, after its performance limits) was below / above
        the TAS in some step (both: the sign of the interval's TAS change), 0 where it held."""
        bs = self.bs
        self._check_owner()
        n = round(seconds / self.sub_dt)
        cd, traf = bs.traf.cd, bs.traf
        idx = np.asarray(traf.id2idx(list(track)), dtype=np.int64) if len(track) else np.zeros(0, np.int64)
        tas0 = tas = np.asarray(traf.tas)[idx]
        down, up, tol = np.zeros(len(idx), bool), np.zeros(len(idx), bool), COMMANDED_TOL_KT * KT
        self._track_xy = [self._xy(idx)] if len(idx) else []
        for _ in range(n):
            bs.sim.step()
            self._collect_los()
            if len(idx):  # the target this step flew to against the TAS it started from
                gap = np.asarray(traf.aporasas.tas)[idx] - tas
                down |= gap < -tol
                up |= gap > tol
                tas = np.asarray(traf.tas)[idx]
                self._track_xy.append(self._xy(idx))
        # BlueSky runs its CD before moving the aircraft, so its checks in this interval saw the positions at
        # 0 .. n-1 steps: check the final one too (an env may delete an aircraft now; a pair still in LOS at
        # the next step is not counted twice: CD counts a pair when it enters LOS).
        if bs.traf.ntraf > 1:
            cd.update(bs.traf, bs.traf)
            self._collect_los()
        self.t += n * self.sub_dt
        both = np.where(tas > tas0, 1, -1)
        return np.where(down & up, both, up.astype(np.int8) - down.astype(np.int8)).astype(np.int8)

    def _xy(self, idx) -> np.ndarray:
        """Local x, y (nm) of the aircraft at BlueSky indices `idx`, [n, 2]."""
        traf = self.bs.traf
        return aeqd_forward(np.asarray(traf.lat)[idx], np.asarray(traf.lon)[idx], self.sector.center)

    def _collect_los(self):
        cd = self.bs.traf.cd
        if cd.lospairs_all:  # new LOS events since the last look, as frozensets of ids
            self.referee_pairs.update(frozenset(p) for p in cd.lospairs_all)
            cd.lospairs_all.clear()

    def read(self, acids: list[str]) -> dict[str, np.ndarray]:
        """lat, lon (deg), TAS (kt), CAS (kt), along-track acceleration (kt/s) of the named aircraft."""
        traf = self.bs.traf
        idx = np.asarray(traf.id2idx(list(acids)), dtype=np.int64) if acids else np.zeros(0, np.int64)
        if (idx < 0).any():
            lost = [a for a, i in zip(acids, idx) if i < 0]
            raise BlueSkyError(f"aircraft {lost} are no longer in BlueSky")
        return {
            "lat": np.asarray(traf.lat)[idx],
            "lon": np.asarray(traf.lon)[idx],
            "tas": np.asarray(traf.tas)[idx] / KT,
            "cas": np.asarray(traf.cas)[idx] / KT,
            "acc": np.asarray(traf.ax)[idx] / KT,
        }

    @property
    def aircraft(self) -> list[str]:
        return list(self.bs.traf.id)

