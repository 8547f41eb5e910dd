"""A rule-based speed scheduler: the non-learned reference that shows what learning buys over hand rules.

It reads only what the learned policy reads (the ownship and intruder features of atc_torchrl/envs/features.py
and the two masks), so it runs on any simulator, and it is vectorised over episodes, aircraft and intruders.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase

from ..envs.features import (DIST_SCALE_NM, INT_INT_D_X, INT_OWN_D_X, INT_ROUTE, INT_SPEED, OWN_ROUTE, OWN_SPEED,
                             denorm_speed)
from ..sim.base import ACCELERATE, DECELERATE, HOLD

INF = float("inf")


class RulesPolicy(TensorDictModuleBase):
    """In-trail spacing and first-come-first-served at every crossing; hold otherwise.

    For each active aircraft (the ownship) and its real intruders:
    - in trail: a same-route aircraft ahead closer than `trail_nm` -> decelerate;
    - crossing: an intruder on another route whose arrival at the shared intersection (each aircraft's
      distance to it over its own speed; an aircraft past it has a negative time) is less than
      `gap_nm` of the ownship's flight apart (|t_own - t_int| * v_own < gap_nm; for two aircraft at
      similar speeds their closest approach is about that along-track gap), looked at only while the
      ownship is within `horizon_nm` of the intersection and not both have passed it: the later one
      (t_own >= t_int) decelerates, the earlier one accelerates, unless it has a same-route aircraft
      ahead within 2 * trail_nm (speeding into its leader would trade one conflict for another);
    - a same-route aircraft behind within `trail_nm` and faster than the ownship, nothing ahead within
      2 * trail_nm -> accelerate, away from it;
    decelerate wins over accelerate; everything else, and every empty slot, holds.

    The defaults are the tuned cell that resolves every conflict of cases A and C with the fewest speed
    changes (the tuning grid and the scores: docs/tuning.md).
    """

    def __init__(self, trail_nm: float = 5.0, gap_nm: float = 6.0, horizon_nm: float = 90.0,
                 prefix=("agents",)):
        super().__init__()
        self.trail_nm, self.gap_nm, self.horizon_nm = float(trail_nm), float(gap_nm), float(horizon_nm)
        p = tuple(prefix)
        self.in_keys = [(*p, "observation"), (*p, "intruders"), (*p, "intruder_mask"), (*p, "mask")]
        self.out_keys = [(*p, "action")]

    def forward(self, td):
        own, intr, imask, mask = (td.get(k) for k in self.in_keys)
        td.set(self.out_keys[0], self.act(own, intr, imask.bool(), mask.bool()))
        return td

    def act(self, own, intr, imask, mask):
        """observation [..., 5], intruders [..., K, 7] (or 17: env.features=relative keeps these columns),
        intruder mask [..., K], slot mask [...] -> actions."""
        v_own = denorm_speed(own[..., OWN_SPEED]).clamp_min(1.0).unsqueeze(-1)  # kt, [..., 1]
        v_int = denorm_speed(intr[..., INT_SPEED]).clamp_min(1.0)  # [..., K]
        own_dx = intr[..., INT_OWN_D_X] * DIST_SCALE_NM  # nm: to the intersection, or the signed same-route gap
        int_dx = intr[..., INT_INT_D_X] * DIST_SCALE_NM
        same = imask & (intr[..., INT_ROUTE] == own[..., OWN_ROUTE].unsqueeze(-1))
        cross = imask & ~same

        ahead = torch.where(same & (own_dx > 0), own_dx, INF).amin(-1)  # nm to the closest leader
        behind = same & (own_dx < 0) & (-own_dx < self.trail_nm) & (v_int > v_own)

        # Times to the intersection in units of the ownship's flight: (t_own - t_int) * v_own, nm.
        lag = own_dx - int_dx * v_own / v_int
        near = cross & ((own_dx > 0) | (int_dx > 0)) & (own_dx < self.horizon_nm) & (lag.abs() < self.gap_nm)
        later = (near & (lag >= 0)).any(-1)
        earlier = (near & (lag < 0)).any(-1)

        free_ahead = ahead >= 2.0 * self.trail_nm
        dec = (ahead < self.trail_nm) | later
        acc = ~dec & free_ahead & (earlier | behind.any(-1))
        action = torch.where(dec, DECELERATE, torch.where(acc, ACCELERATE, HOLD))
        return torch.where(mask, action, HOLD).long()
