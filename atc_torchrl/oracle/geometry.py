"""The conflict zones of a sector for the oracle: where two aircraft on two routes (or one) would be too close.

For routes a and b, the unsafe set is {(s_a, s_b): |pos_a(s_a) - pos_b(s_b)| < sep} in the plane of the two
distances flown, sampled on a grid of `h` nm (inflated by h, so that the continuum between samples is covered).
Each connected component is a zone: a crossing's blob, a merge's converging leg and shared band, a same-route
band. A pair of trajectories (s_a(t), s_b(t)) is monotone in both, so it passes a zone either below it (a goes
first) or above it (b goes first), and either is a staircase of linear conditions on the passage times:
"when the first one is at X, the second one has not yet reached Y" (t_second(Y) >= t_first(X)), one per grid
column (row) of the zone, dominated ones pruned. Exact for the route geometry whatever it is (straight
crossings, multi-segment routes, merges, diverges), and independent of the speeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage


@dataclass(frozen=True)
class Zone:
    """One conflict zone of routes (a, b). first_a: rows (X on a, Y on b) of "a passes first"; first_b: rows
    (X on b, Y on a) of "b passes first"; extents: the zone's range of s on a and on b (nm)."""

    first_a: np.ndarray  # [n, 2]
    first_b: np.ndarray  # [n, 2]
    a_range: tuple
    b_range: tuple


def _staircase(lab_mask: np.ndarray, s_first: np.ndarray, s_second: np.ndarray, h: float, l_first: float):
    """Rows (X, Y) of "the aircraft on the axis-0 route passes first" for one zone mask [n_first, n_second]:
    per column i of the zone, when the first is at the column's end X, the second is below the zone's
    lowest cell of that column, Y. Keeps the rows not implied by a later one (later X, lower or equal Y)."""
    cols = np.nonzero(lab_mask.any(1))[0]
    low = lab_mask[cols].argmax(1)  # the lowest zone cell of each column
    x = np.minimum(s_first[cols] + h / 2, l_first)
    y = np.maximum(s_second[low] - h / 2, 0.0)
    later_min = np.minimum.accumulate(y[::-1])[::-1]  # min of y over this column and the later ones
    keep = np.ones(len(y), dtype=bool)
    keep[:-1] = y[:-1] < later_min[1:]
    return np.stack([x[keep], y[keep]], -1)


def route_grid(sectors, r: int, extent: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid s (nm) on global route r up to `extent` and its positions [n, 2] (local nm)."""
    s = np.arange(0.0, extent + 1e-9, h)
    if extent - s[-1] > 1e-6:
        s = np.append(s, extent)
    pos = sectors.locate(torch.full((len(s),), r, dtype=torch.long, device=sectors.device),
                         torch.tensor(s, dtype=torch.float32, device=sectors.device))
    return s, pos.double().cpu().numpy()


class SectorGeometry:
    """Zones of every ordered route pair of a SectorSet, computed on demand and cached by (a, b, sep).

    extent[r]: how far along route r an aircraft can be while still in the sector (it leaves at the goal
    radius, up to one step later); end[r]: where it leaves (length - goal radius)."""

    def __init__(self, sectors, goal_radius_nm: float, reach_past_nm: float, h: float = 0.4):
        self.sectors, self.h = sectors, float(h)
        length = sectors.length.double().cpu().numpy()
        self.end = length - goal_radius_nm
        self.extent = np.minimum(length, self.end + reach_past_nm)
        self._grids, self._zones = {}, {}

    def grid(self, r: int):
        if r not in self._grids:
            self._grids[r] = route_grid(self.sectors, r, float(self.extent[r]), self.h)
        return self._grids[r]

    def zones(self, a: int, b: int, sep: float) -> list[Zone]:
        """The zones of routes (a, b), in one order for (a, b) and (b, a) (the same zone has the same index)."""
        key = (min(a, b), max(a, b), round(float(sep), 4))
        if key not in self._zones:
            self._zones[key] = self._compute(key[0], key[1], float(sep))
        if a <= b:
            return self._zones[key]
        return [Zone(z.first_b, z.first_a, z.b_range, z.a_range) for z in self._zones[key]]

    def _compute(self, a: int, b: int, sep: float) -> list[Zone]:
        sa, pa = self.grid(a)
        sb, pb = self.grid(b)
        d = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1))
        unsafe = d < sep + self.h
        lab, n = ndimage.label(unsafe, structure=np.ones((3, 3), dtype=bool))
        zones = []
        for c in range(1, n + 1):
            mask = lab == c
            ia, ib = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
            zones.append(Zone(
                first_a=_staircase(mask, sa, sb, self.h, float(self.extent[a])),
                first_b=_staircase(mask.T, sb, sa, self.h, float(self.extent[b])),
                a_range=(max(sa[ia[0]] - self.h / 2, 0.0), min(sa[ia[-1]] + self.h / 2, self.extent[a])),
                b_range=(max(sb[ib[0]] - self.h / 2, 0.0), min(sb[ib[-1]] + self.h / 2, self.extent[b])),
            ))
        return zones
