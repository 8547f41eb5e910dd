"""SectorSet: the routes of one or more sectors as torch tensors with GLOBAL route indexing.

Routes of all sectors are concatenated (sector s owns global routes route_offset[s] .. + num_routes[s]).
Each sector keeps its own AEQD frame: episodes of different sectors never interact, so their routes
never cross here and no common frame is needed.

Shared stretches (merges, diverges) per ordered pair (a, b) of global routes: route a flies it for s_a in
[trail_a0, trail_a1], route b at s_a + trail_off (no stretch: -1, -1, 0). Arrival streams per sector:
stream_routes [S, Smax, Bmax] local route indices of each stream's branches (-1 padding).
"""

from __future__ import annotations

import torch

from .sector import Sector

_TENSORS = ("route_offset", "num_routes", "route_sector", "route_local", "num_points",
            "wp", "cum", "length", "seg_dir", "cross_s_self", "cross_s_other", "cross_count",
            "trail_a0", "trail_a1", "trail_off", "num_streams", "stream_routes", "stream_branches")


class SectorSet:
    def __init__(self, sectors: list[Sector], device="cpu"):
        if not sectors:
            raise ValueError("SectorSet needs at least one sector")
        self.sectors = list(sectors)
        self.sector_names = [s.name for s in sectors]
        self.route_names = [f"{s.name}/{n}" for s in sectors for n in s.route_names]  # global, for logs
        xys = [torch.tensor(xy, dtype=torch.float64) for s in sectors for xy in s.waypoints_xy]
        cums = [torch.tensor(c, dtype=torch.float64) for s in sectors for c in s.cum_dist]
        G, P = len(xys), max(len(x) for x in xys)
        self.num_global = G

        counts = [s.num_routes for s in sectors]
        self.num_routes = torch.tensor(counts, dtype=torch.long)
        self.route_offset = torch.cumsum(self.num_routes, 0) - self.num_routes
        self.route_sector = torch.repeat_interleave(torch.arange(len(sectors)), self.num_routes)
        self.route_local = torch.cat([torch.arange(n) for n in counts])
        self.num_points = torch.tensor([len(x) for x in xys], dtype=torch.long)

        # Pad by repeating the last point / total: padded segments have zero length and are never selected.
        wp = torch.stack([torch.cat([x, x[-1:].expand(P - len(x), 2)]) for x in xys])
        cum = torch.stack([torch.cat([c, c[-1:].expand(P - len(c))]) for c in cums])
        seg = wp[:, 1:] - wp[:, :-1]
        seg_len = seg.norm(dim=-1, keepdim=True)
        seg_dir = seg / seg_len.clamp_min(1e-12)
        for g, n in enumerate(self.num_points.tolist()):  # padded segments keep the last real direction
            seg_dir[g, n - 1:] = seg_dir[g, n - 2]
        self.wp, self.cum, self.length, self.seg_dir = wp.float(), cum.float(), cum[:, -1].float(), seg_dir.float()

        # Crossings per ordered pair of global routes, sorted along the first route, padded with -1.
        pairs = {}
        for s, sec in enumerate(sectors):
            off = int(self.route_offset[s])
            for c in sec.crossings:
                a, b = off + c.route_a, off + c.route_b
                pairs.setdefault((a, b), []).append((c.s_a, c.s_b))
                pairs.setdefault((b, a), []).append((c.s_b, c.s_a))
        C = max([1] + [len(v) for v in pairs.values()])
        self.cross_s_self = torch.full((G, G, C), -1.0)
        self.cross_s_other = torch.full((G, G, C), -1.0)
        self.cross_count = torch.zeros((G, G), dtype=torch.long)
        for (a, b), lst in pairs.items():
            lst.sort()
            self.cross_count[a, b] = len(lst)
            self.cross_s_self[a, b, : len(lst)] = torch.tensor([p[0] for p in lst])
            self.cross_s_other[a, b, : len(lst)] = torch.tensor([p[1] for p in lst])
        self._shared_and_streams(sectors, G)
        self.device = torch.device("cpu")
        if torch.device(device) != self.device:
            self._move(device)

    def _shared_and_streams(self, sectors, G):
        # (a, b) and (b, a) from one stretch, in float64: a0' = a0 + off, a1' = a1 + off, off' = -off exactly
        a0, a1, off = torch.full((G, G), -1.0, dtype=torch.float64), torch.full((G, G), -1.0, dtype=torch.float64), \
            torch.zeros((G, G), dtype=torch.float64)
        for s, sec in enumerate(sectors):
            o = int(self.route_offset[s])
            for sh in sec.shared:
                a, b, d = o + sh.route_a, o + sh.route_b, sh.b0 - sh.a0
                a0[a, b], a1[a, b], off[a, b] = sh.a0, sh.a1, d
                a0[b, a], a1[b, a], off[b, a] = sh.a0 + d, sh.a1 + d, -d
        self.trail_a0, self.trail_a1, self.trail_off = a0.float(), a1.float(), off.float()
        self.has_shared = bool((a1 >= 0).any())  # any shared stretch in the set (a host bool: no read in a graph)
        streams = [sec.streams for sec in sectors]
        S, smax = len(sectors), max(len(st) for st in streams)
        bmax = max(len(br) for st in streams for br in st)
        self.num_streams = torch.tensor([len(st) for st in streams], dtype=torch.long)
        self.stream_routes = torch.full((S, smax, bmax), -1, dtype=torch.long)
        self.stream_branches = torch.zeros((S, smax), dtype=torch.long)
        for s, st in enumerate(streams):
            for k, br in enumerate(st):
                self.stream_routes[s, k, : len(br)] = torch.tensor(br)
                self.stream_branches[s, k] = len(br)
        self.has_diverge = bmax > 1  # any stream with more than one branch in the set

    def _move(self, device):
        for k in _TENSORS:
            setattr(self, k, getattr(self, k).to(device))
        self.device = torch.device(device)

    def to(self, device) -> "SectorSet":
        """A new SectorSet on `device` (the sectors themselves are immutable and shared)."""
        new = object.__new__(SectorSet)
        new.__dict__.update(self.__dict__)
        new._move(device)
        return new

    @property
    def num_sectors(self) -> int:
        return len(self.sectors)

    def locate(self, route: torch.Tensor, s: torch.Tensor, with_heading: bool = False):
        """Position [..., 2] (local nm) at distance s along global route (same shapes, any shape).

        s is clamped to [0, length]: past the end an aircraft stays at the last segment's end.
        with_heading=True also returns the unit direction [..., 2] of the segment it is on.
        """
        s = torch.minimum(s.clamp_min(0.0), self.length[route])
        cum = self.cum[route]  # [..., P]
        # segment k = number of interior vertices passed, limited to the route's last real segment
        k = (s.unsqueeze(-1) >= cum[..., 1:]).sum(-1)
        k = torch.minimum(k, self.num_points[route] - 2)
        d = self.seg_dir[route, k]
        xy = self.wp[route, k] + (s - torch.gather(cum, -1, k.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1) * d
        return (xy, d) if with_heading else xy

    def project(self, route: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """Distance along global route (nm) of the route point nearest to xy [..., 2]: the inverse of locate.

        Used to read a BlueSky position back as distance flown; the nearest segment wins (fly-by turns cut
        corners, so a point near a vertex may belong to either segment: both give nearly the same s).
        """
        wp, d = self.wp[route], self.seg_dir[route]  # [..., P, 2], [..., P-1, 2]
        cum = self.cum[route]
        a, start, seg_len = wp[..., :-1, :], cum[..., :-1], cum[..., 1:] - cum[..., :-1]
        rel = xy.unsqueeze(-2) - a
        u = torch.minimum((rel * d).sum(-1).clamp_min(0.0), seg_len)
        dist = (rel - u.unsqueeze(-1) * d).norm(dim=-1)
        k = dist.argmin(-1, keepdim=True)
        return (start + u).gather(-1, k).squeeze(-1)
