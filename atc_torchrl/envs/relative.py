"""env.features=relative: the observation without route indices, plus the encounter's geometry in the
ownship's own frame; the same values for the same traffic on any sector, rotated or moved (features.py has
the columns and their scales).

Tracks come from the route geometry at each aircraft's s (SectorSet.locate): the vector simulator flies
exactly that direction, BlueSky its route's track. One formula (`encounter`) for the pairwise [E, M, M]
tensors (observation.py's `pairwise_relative`, the reference) and the [E, M, K] selected intruders
(`relative`, what the env emits), as pair_terms is for the paper's columns.
"""

from __future__ import annotations

import torch

from atc_torchrl.envs import features as F

_T_X = F.DIST_SCALE_NM * 3600.0 / F.TIME_SCALE_S  # (dx / DIST_SCALE_NM) / (v kt) -> time / TIME_SCALE_S
_TCPA_MAX_H = F.TCPA_CLIP * F.TIME_SCALE_S / 3600.0
_EPS_KT2 = 1e-6  # |relative velocity|^2 below this: a constant distance, the closest approach is now


def tracks(sectors, route, s):
    """Unit track [..., 2] of aircraft on global `route` at distance s: its route segment's direction."""
    return sectors.locate(route, s, with_heading=True)[1]


def encounter(pos_o, h_o, v_o, pos_i, h_i, v_i, own_dx, int_dx):
    """The relative columns (INT_COS .. INT_D_CPA) [..., 10] of ownships o and intruders i, any broadcastable
    shapes: positions and unit tracks [..., 2] (nm), TAS [...] (kt); own_dx, int_dx the normalised
    INT_OWN_D_X, INT_INT_D_X columns [...] (nm / DIST_SCALE_NM)."""
    hx, hy = h_o.unbind(-1)
    ix, iy = h_i.unbind(-1)
    dx, dy = (pos_i - pos_o).unbind(-1)
    wx, wy = v_i * ix - v_o * hx, v_i * iy - v_o * hy  # relative velocity (kt)
    vo, vi = v_o.clamp_min(1.0), v_i.clamp_min(1.0)  # (empty slots have v = 0: never a 0 / 0)
    w2 = wx * wx + wy * wy
    t = (-(dx * wx + dy * wy) / w2.clamp_min(_EPS_KT2)).clamp(0.0, _TCPA_MAX_H)  # hours to the closest approach
    cx, cy = dx + wx * t, dy + wy * t
    cols = [
        hx * ix + hy * iy, hx * iy - hy * ix,
        (dx * hx + dy * hy) / F.DIST_SCALE_NM, (dy * hx - dx * hy) / F.DIST_SCALE_NM,
        (wx * hx + wy * hy) / F.VREL_SCALE_KT, (wy * hx - wx * hy) / F.VREL_SCALE_KT,
        (own_dx * _T_X / vo).clamp(-F.TIME_CLIP, F.TIME_CLIP), (int_dx * _T_X / vi).clamp(-F.TIME_CLIP, F.TIME_CLIP),
        t * (3600.0 / F.TIME_SCALE_S), torch.sqrt(cx * cx + cy * cy) / F.DIST_SCALE_NM,
    ]
    return torch.stack(torch.broadcast_tensors(*cols), dim=-1)


def _take(x, idx):
    """x [E, M, ...] at slots idx [E, ...] -> [E, idx dims..., x's trailing dims]."""
    e, flat = idx.shape[0], idx.reshape(idx.shape[0], -1)
    if x.dim() == 2:
        return x.gather(1, flat).view(idx.shape)
    return x.gather(1, flat.unsqueeze(-1).expand(e, flat.shape[1], x.shape[-1])).view(*idx.shape, x.shape[-1])


def relative(sectors, own, intruders, maskf, route, s, v, pos, activef, index, rows=None):
    """The paper's ownship [E, M, 5] and intruder [E, R, K, 7] features -> the relative ones: OWN_ROUTE 1.0 on
    active slots, INT_ROUTE 1.0 for a same-route or in-trail intruder (the paper's columns give it: the
    env writes the ownship's route for in-trail ones), the encounter columns appended -> [E, R, K, 17].

    index [E, R, K]: each intruder's slot; rows [E, R]: each row's ownship slot (None: row = slot, R = M).
    pos is the masked position (pos * active), activef the float mask; masked entries end +-0.0."""
    own_route = own[..., F.OWN_ROUTE] if rows is None else own[..., F.OWN_ROUTE].gather(1, rows)
    same = (intruders[..., F.INT_ROUTE] == own_route.unsqueeze(-1)).to(intruders.dtype)
    h = tracks(sectors, route, s)
    if rows is None:
        pos_o, h_o, v_o = pos.unsqueeze(-2), h.unsqueeze(-2), v.unsqueeze(-1)
    else:
        pos_o, h_o, v_o = _take(pos, rows).unsqueeze(-2), _take(h, rows).unsqueeze(-2), _take(v, rows).unsqueeze(-1)
    extra = encounter(pos_o, h_o, v_o, _take(pos, index), _take(h, index), _take(v, index),
                      intruders[..., F.INT_OWN_D_X], intruders[..., F.INT_INT_D_X])
    intruders = torch.cat([intruders[..., : F.INT_ROUTE], same.unsqueeze(-1), intruders[..., F.INT_ROUTE + 1:],
                           extra], dim=-1) * maskf.unsqueeze(-1)
    own = torch.cat([own[..., : F.OWN_ROUTE], activef.unsqueeze(-1), own[..., F.OWN_ROUTE + 1:]], dim=-1)
    return own, intruders

