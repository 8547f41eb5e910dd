"""BlueSky stack commands of an episode and the scenario (.scn) file that replays it in BlueSky.

Both backends speak these commands: the BlueSky backend sends them, the fast backend can record them, so an
episode from either one replays in BlueSky's own interface (`IC file.scn`, or `bluesky --scenfile file.scn`).
"""

from __future__ import annotations

import os
from pathlib import Path

from atc_torchrl.airspace.geo import initial_bearing_deg
from atc_torchrl.sim.base import ACCELERATE, DECELERATE


PERF_MODELS = {"legacy": "LEGACY", "openap": "OPENAP"}  # our name -> BlueSky's PERFBASE implementation


def setup_commands(performance: str, dt_s: float, cd_zone_nm: float) -> list[str]:
    """Simulator settings of an episode: performance model, time step, BlueSky's CD with our zone, no CR."""
    return [
        f"IMPL PERFBASE {PERF_MODELS[performance]}",
        f"DT {dt_s:g}",
        "CDMETHOD STATEBASED",
        f"ZONER {cd_zone_nm:g}",
        "RESO OFF",
    ]


def create_commands(acid: str, lat, lon, alt_ft: float, cas_kt: float) -> list[str]:
    """CRE at the route start heading for its second point, the rest as waypoints, flown by LNAV at FL."""
    hdg = float(initial_bearing_deg(lat[0], lon[0], lat[1], lon[1]))
    cmds = [f"CRE {acid} A320 {lat[0]:.6f} {lon[0]:.6f} {hdg:.4f} {alt_ft:.0f} {cas_kt:.4f}"]
    cmds += [f"ADDWPT {acid} {la:.6f} {lo:.6f}" for la, lo in zip(lat[1:], lon[1:])]
    return cmds + [f"LNAV {acid} ON", f"VNAV {acid} OFF"]


def speed_command(acid: str, cas_kt: float) -> str:
    """Decelerate / accelerate command the target CAS; hold re-commands the current CAS."""
    return f"SPD {acid} {cas_kt:.4f}"


def delete_command(acid: str) -> str:
    return f"DEL {acid}"


def stamp(t_s: float) -> str:
    """BlueSky's scenario time stamp HH:MM:SS.ss."""
    h, rem = divmod(t_s, 3600.0)
    m, s = divmod(rem, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{s:05.2f}"


def write_scn(path, log: list[tuple[float, str]], header: str = "") -> Path:
    """Write (time s, command) pairs as a .scn file, atomically (a half-written scenario never replaces one)."""
    path = Path(path)
    if path.suffix != ".scn":
        path = path.with_suffix(".scn")
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"{stamp(t)}>{cmd}" for t, cmd in sorted(log, key=lambda tc: tc[0])]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


# ----- a traffic state's events as commands (both simulators; one episode, E = 1) --------------------------
class Commands:
    """The commands of one episode's events, from the traffic state: what BlueSky is sent, and what the
    fast simulator records, so that an episode from either replays in BlueSky."""

    def __init__(self, sectors, dynamics, aircraft: int):
        self.sectors, self.dynamics, self.acids = sectors, dynamics, aircraft_ids(aircraft)
        d = dynamics
        self._target = {DECELERATE: d.cas_decel_target_kt, ACCELERATE: d.cas_accel_target_kt}

    def create(self, state, slots) -> list[str]:
        """The entering aircraft of these slots, at their route starts at the initial speed."""
        cmds, d = [], self.dynamics
        sector = self.sectors.sectors[int(state["sector"][0])]
        for k in slots:
            latlon = sector.waypoints_latlon[int(self.sectors.route_local[state["route"][0, k]])]
            cmds += create_commands(self.acids[k], latlon[:, 0], latlon[:, 1], d.altitude_ft, d.cas_init_kt)
        return cmds

    def advise(self, slots, actions, cas_now) -> list[str]:
        """One SPD per active aircraft: decelerate / accelerate command their targets, hold its current CAS."""
        return [speed_command(self.acids[k], self._target.get(a, c)) for k, a, c in zip(slots, actions, cas_now)]

    def delete(self, slots) -> list[str]:
        return [delete_command(self.acids[k]) for k in slots]


def slots_of(mask) -> list[int]:
    """Slot indices where a [1, M] (or [M]) mask is True."""
    return mask.reshape(-1).nonzero().squeeze(-1).tolist()


def aircraft_ids(aircraft: int) -> list[str]:
    width = max(3, len(str(aircraft - 1)))
    return [f"AC{k:0{width}d}" for k in range(aircraft)]
