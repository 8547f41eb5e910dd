"""`RESO D2MAVA`: the ATCTORCHRL plugin's policy as one of BlueSky's conflict resolution methods, speed only.

BlueSky's own conflict detection picks the aircraft (`ASAS ON`, the zone ZONER, look-ahead DTLOOK), as for
`RESO MVP`: an aircraft in conflict flies the speed the policy advised it at the last decision step (the
TAS its advisory commands: controller.resolution_speeds) until past the closest point of approach, then
resumes its own navigation (BlueSky's resumenav); heading, altitude and vertical speed stay the
autopilot's. The policy and sector are the plugin's (ATCTORCHRL POLICY / SECTOR); without them the method
changes nothing.
"""

from __future__ import annotations

from bluesky.traffic.asas import ConflictResolution

from atc_torchrl.bluesky_plugin.controller import CONTROLLER


class D2MAVA(ConflictResolution):
    """The trained speed advisories as BlueSky's conflict resolution (selected by name: RESO D2MAVA)."""

    def resolve(self, conf, ownship, intruder):
        return ownship.ap.trk, CONTROLLER.resolution_speeds(ownship), ownship.ap.vs, ownship.ap.alt
