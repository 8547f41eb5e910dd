"""The BlueSky backend on a BlueSky that runs its own loop (the plugin's): `LiveSim`, and which of BlueSky's
aircraft fly the sector's routes.

`LiveSim` is `BlueSkySim` (sim/bluesky.py) with the clock inverted: BlueSky flies on its own, so `advance`
reads what it flew since the last decision (the same `flown`: position projected onto the route, TAS,
acceleration, every pair's closest approach on the 1 s track the plugin recorded) instead of flying, and
`update` deletes the aircraft that left; nothing is created or cleared. The advisories go out through the
backend's own `advise` (the SPD commands `evaluate simulator=bluesky` sends). Callsigns are the scenario's:
slot k of the env is the k-th aircraft to enter.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
import yaml

from atc_torchrl.airspace.geo import aeqd_forward
from atc_torchrl.sim.bluesky import BlueSkySim, attach
from atc_torchrl.sim.scenario_file import slots_of

WAYPOINT_TOL_DEG = 1e-4  # a flight plan's waypoint is the route's point within this (~10 m; .scn: 6 decimals)
ROUTE_TOL_NM = 1.0  # an aircraft on a matched route is at most this far from it (else it flies elsewhere)


class LiveSim(BlueSkySim):
    """BlueSkySim flying nothing itself: the plugin's BlueSky flies, this reads (see the module doc)."""

    def __init__(self, cfg, sectors, dynamics, aircraft: int):
        attach(self)  # the running BlueSky, without init (BlueSkySim's constructor then finds it)
        super().__init__(sectors, dynamics, cfg.step_s, aircraft, performance=cfg.performance,
                         sub_dt=cfg.bluesky.dt_s, cd_zone_nm=cfg.los_nm, dynamics_overrides=cfg.dynamics,
                         resolution=cfg.bluesky.resolution)
        self.commands.acids = [""] * aircraft  # slot -> the scenario's callsign, as aircraft enter
        self.tracked: list[str] = []  # the callsigns advised at the last decision, whose track is recorded

    def start(self, state, idx):
        """Nothing to start: BlueSky has the traffic."""

    def begin_track(self, slots):
        """A decision: record the track of these slots from now until the next one."""
        self.tracked = [self.commands.acids[k] for k in slots]
        self._track_xy = [self._positions()] if slots else []

    def record(self):
        """After each BlueSky step: the tracked aircraft's positions, the referee's new LOS pairs."""
        if self.tracked:
            self._track_xy.append(self._positions(self._track_xy[-1]))
        self._collect_los()

    def _positions(self, last=None) -> np.ndarray:
        """Local x, y [n, 2] of the tracked aircraft; one BlueSky no longer has keeps its last position."""
        idx = np.asarray(self.bs.traf.id2idx(self.tracked), dtype=np.int64)
        xy = self._xy(np.maximum(idx, 0)) if len(idx) else np.zeros((0, 2))
        gone = idx < 0
        if gone.any():
            xy[gone] = last[gone] if last is not None else np.nan
        return xy

    def advance(self, state, action, active, target=None):
        """The step BlueSky flew since the last decision -> (s, v, acc, pos), closest_nm; like `fly`, BlueSky's
        CD checks the final positions too (it runs before moving the aircraft)."""
        slots = slots_of(active)
        keep = [self.tracked.index(self.commands.acids[k]) for k in slots]  # vanished aircraft left the step
        self._track_xy = [xy[keep] for xy in self._track_xy] if slots else []
        traf = self.bs.traf
        if traf.ntraf > 1:
            traf.cd.update(traf, traf)
            self._collect_los()
        self.closest_nm = self._closest(slots, state["pos"].shape[1])
        return self.flown(state, slots)

    def update(self, state, left, entering):
        """Delete the aircraft that left (goal reached, or removed on a LOS) and that BlueSky still has."""
        present = set(self.bs.traf.id)
        gone = [k for k in slots_of(left) if self.commands.acids[k] in present]
        if gone:
            self.run(self.commands.delete(gone))

    def run(self, commands, record=False):
        super().run(commands, record=False)  # BlueSky's own recorder keeps what it was sent

    def stats(self):
        """The referee's counts over the sector's aircraft only (the scenario may fly others)."""
        ours = set(filter(None, self.commands.acids))
        self.referee_pairs = {p for p in self.referee_pairs if p <= ours}
        return super().stats()


def flight_plan(traf, i: int) -> np.ndarray:
    """Aircraft i's flight-plan waypoints [n, 2] (lat, lon deg)."""
    route = traf.ap.route[i]
    return np.column_stack([np.asarray(route.wplat, float), np.asarray(route.wplon, float)]).reshape(-1, 2)


def match_route(sectors, traf, i: int, sector: int | None):
    """The global route aircraft i flies: its flight plan is the tail of the route's points and it is near
    the route (the longest matching tail wins; merging routes share theirs). None if none (or no flight plan
    yet: the caller retries). `sector`: only that sector's routes (an episode flies one sector)."""
    plan = flight_plan(traf, i)
    if not len(plan):
        return None
    best, best_n = None, 0
    for g in range(int(sectors.num_global)):
        sec = int(sectors.route_sector[g])
        if sector is not None and sec != sector:
            continue
        pts = sectors.sectors[sec].waypoints_latlon[int(sectors.route_local[g])]
        n = len(plan)
        if n >= len(pts) or np.abs(pts[-n:] - plan).max() > WAYPOINT_TOL_DEG or n <= best_n:
            continue
        xy = torch.as_tensor(aeqd_forward(np.array([traf.lat[i]]), np.array([traf.lon[i]]),
                                          sectors.sectors[sec].center), dtype=torch.float32)
        route = torch.tensor([g])
        if float((sectors.locate(route, sectors.project(route, xy)) - xy).norm()) <= ROUTE_TOL_NM:
            best, best_n = g, n
    return best


def sector_from_traffic(traf, name: str = "scenario") -> str:
    """A sector file of the routes the aircraft fly now (each distinct flight plan, from the first aircraft
    flying it) -> its path: `ATCTORCHRL SECTOR` without a case."""
    routes, seen = [], set()
    for i, acid in enumerate(traf.id):
        plan = flight_plan(traf, i)
        key = tuple(np.round(plan, 4).ravel())
        if len(plan) and key not in seen:
            seen.add(key)
            points = [[float(traf.lat[i]), float(traf.lon[i])]] + plan.tolist()
            routes.append({"name": f"R{len(routes)}_{acid}", "waypoints": points})
    if not routes:
        return ""
    fl = round(float(np.median(np.asarray(traf.alt))) / 0.3048 / 100.0)
    out = Path(tempfile.mkdtemp(prefix="atctorchrl_")) / f"{name}.yaml"
    out.write_text(yaml.safe_dump({"name": name, "flight_level": fl, "routes": routes}, sort_keys=False))
    return str(out)
