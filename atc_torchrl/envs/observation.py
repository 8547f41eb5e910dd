"""Intruder selection and the observation features, computed from the traffic state (both backends).

All work is pairwise over the M aircraft slots of each episode: [E, M, M] tensors, no Python loops.
"""

from __future__ import annotations

import torch

from atc_torchrl.envs import features as F
from atc_torchrl.envs.relative import encounter, relative, tracks
from atc_torchrl.envs.separation import FAR, compact, expand_rows, pair_valid


def pair_terms(sectors, route_o, s_o, pos_o, route_i, s_i, pos_i):
    """Distance and intersection distances of ownships o and intruders i (any broadcastable shapes [..., N];
    positions [..., N, 2]): (dist, own_dx, int_dx, same route or in trail, crossing ahead of both). In trail:
    both inside the stretch their routes share (after a merge, before a diverge), seen as on one route.

    One formula for the pairwise [E, M, M] tensors (o = row, i = column) and for the [E, M, K] entries of the
    selected intruders, so the features of an intruder are exactly its entry of the pairwise tensors.
    """
    g, c = sectors.cross_s_self.shape[1], sectors.cross_s_self.shape[2]
    dist = (pos_o - pos_i).norm(dim=-1)
    pair = route_o * g + route_i
    s_own = sectors.cross_s_self.view(g * g, c)[pair]  # [..., N, C] crossing distance along ownship route
    s_int = sectors.cross_s_other.view(g * g, c)[pair]
    if c == 1:  # straight routes cross at most once: no choice to make (the common, fast case)
        s_own, s_int = s_own.squeeze(-1), s_int.squeeze(-1)
        real = s_own >= 0
        has_ahead = real & (s_own > s_o) & (s_int > s_i)
        own_dx, int_dx = s_own - s_o, s_int - s_i
        crosses = real
    else:
        so, si = s_o.unsqueeze(-1), s_i.unsqueeze(-1)
        real = s_own >= 0
        ahead = real & (s_own > so) & (s_int > si)
        has_ahead = ahead.any(-1)
        # The relevant crossing: the next one ahead of both (crossings are sorted along the ownship's
        # route); with none ahead (a passed crossing, seen by proximity), the one nearest the ownship.
        nearest = torch.where(real, (s_own - so).abs(), FAR).argmin(-1)
        pick = torch.where(has_ahead, ahead.to(torch.int8).argmax(-1), nearest).unsqueeze(-1)
        own_dx = s_own.gather(-1, pick).squeeze(-1) - s_o
        int_dx = s_int.gather(-1, pick).squeeze(-1) - s_i
        crosses = real.any(-1)
    same, gap = route_o == route_i, s_i - s_o
    if sectors.has_shared:  # both inside the stretch two routes share: in trail, as on one route (a python
        # bool: sectors without a stretch, A to D, keep their graphs and values)
        trail, trail_gap = trail_terms(sectors, pair, s_o, s_i)
        gap, same = torch.where(same, gap, torch.where(trail, trail_gap, gap)), same | trail
    # Same route (or in trail): the "intersection" is the intruder itself (signed gap, intruder ahead > 0;
    # see features.py).
    own_dx = torch.where(same, gap, torch.where(crosses, own_dx, 0.0))
    int_dx = torch.where(same | ~crosses, 0.0, int_dx)
    return dist, own_dx, int_dx, same, has_ahead & ~same


def trail_terms(sectors, pair, s_o, s_i):
    """Ownship and intruder on the routes of `pair` (route_o * G + route_i) both inside the stretch their
    routes share (SectorSet.trail_*: route o's s in [a0, a1], route i's in [a0 + off, a1 + off]; none: -1),
    and the signed gap in the ownship's distance (intruder ahead > 0)."""
    a0, a1, off = (t.reshape(-1)[pair] for t in (sectors.trail_a0, sectors.trail_a1, sectors.trail_off))
    trail = (s_o >= a0) & (s_o <= a1) & (s_i >= a0 + off) & (s_i <= a1 + off)
    return trail, (s_i - off) - s_o


def trail_route(sectors, gathered, route_o, s_o, route_i, s_i, own_route):
    """The gathered intruder features [..., K, 4] with the route column of in-trail intruders (trail_terms)
    replaced by the ownship's (own_route [...]): a policy sees them as same-route aircraft."""
    g = sectors.trail_a0.shape[0]
    trail, _ = trail_terms(sectors, route_o.unsqueeze(-1) * g + route_i, s_o.unsqueeze(-1), s_i)
    col = torch.where(trail, own_route.unsqueeze(-1), gathered[..., F.INT_ROUTE])
    return torch.cat([gathered[..., : F.INT_ROUTE], col.unsqueeze(-1)], dim=-1)


def pair_geometry(sectors, route, s, pos, active):
    """Pairwise distance and intersection distances; [E, M, M] each (o = row = ownship, i = column)."""
    return pair_terms(sectors, route.unsqueeze(-1), s.unsqueeze(-1), pos.unsqueeze(-2),
                      route.unsqueeze(-2), s.unsqueeze(-2), pos.unsqueeze(-3))


def pairwise_relative(sectors, route, s, v, acc, pos, active):
    """Every (ownship o = row, intruder i = column) pair's env.features=relative features [E, M, M, 17],
    selected or not (`pos` masked, `active` float): the reference the env's selected entries equal."""
    dist, own_dx, int_dx, same, _ = pair_geometry(sectors, route, s, pos, active)
    per = aircraft_features(sectors, route, s, v, acc, active)[..., : F.INT_ROUTE]  # [E, M, 3]
    e, m = route.shape
    pair = torch.stack([dist, own_dx, int_dx], -1) / F.DIST_SCALE_NM
    h = tracks(sectors, route, s)
    extra = encounter(pos.unsqueeze(-2), h.unsqueeze(-2), v.unsqueeze(-1), pos.unsqueeze(-3), h.unsqueeze(-3),
                      v.unsqueeze(-2), pair[..., 1], pair[..., 2])
    return torch.cat([per.unsqueeze(1).expand(e, m, m, 3), same.to(pair.dtype).unsqueeze(-1), pair, extra], -1)


def qualify(sectors, route, s, pos, active, sel):
    """Which (ownship, intruder) pairs enter the ownship's state, and the pair features; [E, M, M] each.

    `active` is a float mask; returns (qualified float mask, dist, own_dx, int_dx, count [E, M]).
    """
    dist, own_dx, int_dx, same, crossing_ahead = pair_geometry(sectors, route, s, pos, active)
    valid = pair_valid(active) > 0
    qualified = valid & (same | crossing_ahead)
    if sel.same_route_max is not None:  # authors' code: only the closest n same-route aircraft
        d_same = torch.where(qualified & same, dist, FAR)
        rank = d_same.argsort(-1).argsort(-1)
        qualified = qualified & (~same | (rank < sel.same_route_max))
    if sel.range_nm is not None:
        qualified = qualified & (dist <= sel.range_nm)
    if sel.radius_nm > 0:
        qualified = qualified | (valid & (dist < sel.radius_nm))
    q = qualified.to(dist.dtype)
    return q, dist, own_dx, int_dx, q.sum(-1)


def pack(q, dist, k: int, closest: bool):
    """Slot indices [E, M, K] and float mask of the selected intruders.

    closest=False (no ownship has more than k candidates): the qualified intruders are packed in slot order
    by a cumulative sum, much cheaper than a sort; the attention is order-free and the sorting baselines
    sort for themselves. closest=True: the closest k by distance.
    """
    e, m, _ = q.shape
    if closest:
        top, index = (dist + FAR * (1.0 - q)).topk(min(k, m), dim=-1, largest=False, sorted=True)
        maskf = (top < FAR).to(q.dtype)
        if index.shape[-1] < k:
            index, maskf = _pad(index, k), _pad(maskf, k)
        return index * maskf.long(), maskf
    # Unqualified go to a spare column k, and so do those beyond the k-th (the caller then selects by distance).
    cum = q.cumsum(-1)
    slot = torch.where((q > 0) & (cum <= k), cum - 1.0, float(k)).long()
    src = torch.arange(m, device=q.device).expand(e, m, m)
    index = torch.zeros(e, m, k + 1, dtype=torch.long, device=q.device).scatter_(-1, slot, src)[..., :k]
    maskf = (torch.arange(k, device=q.device) < q.sum(-1, keepdim=True)).to(q.dtype)
    return index * maskf.long(), maskf


def _pad(x, k):
    return torch.nn.functional.pad(x, (0, k - x.shape[-1]))


def aircraft_features(sectors, route, s, v, acc, active):
    """The per-aircraft features [E, M, 4] (goal distance, speed, acceleration, route), zero where inactive."""
    d_goal = sectors.length[route] - s
    local = sectors.route_local[route].to(s.dtype)
    return torch.stack(
        [
            d_goal / F.DIST_SCALE_NM,
            (v - F.SPEED_MIN_KT) / (F.SPEED_MAX_KT - F.SPEED_MIN_KT),
            acc / F.ACCEL_SCALE_KTS,
            local / F.ROUTE_SCALE,
        ],
        dim=-1,
    ) * active.unsqueeze(-1)


def ownship_features(per_aircraft, active, los_nm: float):
    own = torch.cat([per_aircraft, torch.full_like(per_aircraft[..., :1], los_nm / F.DIST_SCALE_NM)], dim=-1)
    return own * active.unsqueeze(-1)


def encode(sectors, route, s, v, acc, active, q, dist, own_dx, int_dx, k: int, closest: bool, los_nm: float,
           features: str = "paper", pos=None):
    """Select (pack) and featurise: ownship [E, M, 5], intruders [E, M, K, 7] (features="relative": 17, from
    the masked positions `pos`; envs/relative.py), float mask, slot index."""
    index, maskf = pack(q, dist, k, closest)
    per_aircraft = aircraft_features(sectors, route, s, v, acc, active)
    own = ownship_features(per_aircraft, active, los_nm)
    e, m, _ = index.shape
    flat = index.reshape(e, m * k, 1)
    gathered = per_aircraft.gather(1, flat.expand(e, m * k, 4)).view(e, m, k, 4)
    if sectors.has_shared:
        gathered = trail_route(sectors, gathered, route, s, route.gather(1, flat.view(e, m * k)).view(e, m, k),
                               s.gather(1, flat.view(e, m * k)).view(e, m, k), per_aircraft[..., F.INT_ROUTE])
    pair = torch.stack([dist, own_dx, int_dx], -1) / F.DIST_SCALE_NM  # [E, M, M, 3]
    pair = pair.gather(2, index.unsqueeze(-1).expand(e, m, k, 3))
    intruders = torch.cat([gathered, pair], dim=-1) * maskf.unsqueeze(-1)
    if features == "relative":  # a python str: the paper's graphs and values stay as they were
        own, intruders = relative(sectors, own, intruders, maskf, route, s, v, pos, active, index)
    return own, intruders, maskf, index


def encode_compact(sectors, route, s, v, acc, pos, active, sel, k: int, los_nm: float, w: int,
                   features: str = "paper"):
    """qualify + encode(closest=False) over the active aircraft only (`compact`, width w): ownship [E, M, 5],
    intruders [E, M, K, 7] (or 17: features), float mask [E, M, K] and the candidate count of each compacted
    ownship [E, w].

    Every non-zero entry is bit for bit the one of the full computation (the same pair formula on the same
    aircraft, the same slot order); padding is +0.0 (the full one multiplies slot 0's entries by 0).
    `pos` is the masked position (pos * active), `active` the float mask.
    """
    e, m = route.shape
    per_aircraft = aircraft_features(sectors, route, s, v, acc, active)
    own = ownship_features(per_aircraft, active, los_nm)
    cols, valid, _ = compact(active > 0, w)
    route_c, s_c = route.gather(1, cols), s.gather(1, cols)
    pos_c = pos.gather(1, cols.unsqueeze(-1).expand(e, w, 2))
    q, dist, own_dx, int_dx, count = qualify(sectors, route_c, s_c, pos_c, valid.to(s.dtype), sel)
    index, maskf = pack(q, dist, k, False)  # [E, w, K]: compacted columns
    slot = cols.gather(1, index.reshape(e, w * k))  # [E, w * K]: the intruders' slots
    gathered = per_aircraft.gather(1, slot.unsqueeze(-1).expand(e, w * k, 4)).view(e, w, k, 4)
    if sectors.has_shared:
        own_route = per_aircraft[..., F.INT_ROUTE].gather(1, cols)
        gathered = trail_route(sectors, gathered, route_c, s_c, route.gather(1, slot).view(e, w, k),
                               s.gather(1, slot).view(e, w, k), own_route)
    pair = torch.stack([dist, own_dx, int_dx], -1) / F.DIST_SCALE_NM  # [E, w, w, 3]
    pair = pair.gather(2, index.unsqueeze(-1).expand(e, w, k, 3))
    intruders = torch.cat([gathered, pair], dim=-1) * maskf.unsqueeze(-1)
    if features == "relative":
        own, intruders = relative(sectors, own, intruders, maskf, route, s, v, pos, active,
                                  slot.view(e, w, k), rows=cols)
    return own, expand_rows(intruders, cols, valid, m), expand_rows(maskf, cols, valid, m), count
