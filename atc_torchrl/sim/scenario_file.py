"""BlueSky stack commands of an episode and the scenario (.scn) file that replays it in BlueSky.

Both backends speak these commands: the BlueSky backend sends them, the fast backend can record them, so an
episode from either one replays in BlueSky's own interface (`IC file.scn`, or `bluesky --scenfile file.scn`).
"""

from __future__ import annotations

import os
from pathlib import Path

from atc_torchrl.airspace.geo import initial_bearing_deg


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
