"""How the oracle's programs (planner.py) are solved: without give-ups (`first_come`), with them (`given_up`),
and a plan repaired (`repair`).

Without give-ups: first come, first served at every zone (the orders fixed: a linear program) is the branch
and bound's start, so the MILP never returns a plan worse than it. With give-ups the program is hard for a
branch and bound: a pair relaxes its rows by big-M terms times a fraction of its two give-up binaries, so the
relaxation gives up almost nothing (solved whole from first come, first served, a MILP itself, each solve ran
to its time limit). It is solved in two steps:
1. The fewest given up: the count alone as the objective (integer: HiGHS stops once it proves it); where it
   is not proven in its time and gives up many, a rolling horizon over the arrivals (`solve_windows`: slot k
   is the k-th arrival, and an aircraft meets those near it in time) gives another start, and the count goes
   on from the better one.
2. The least flight time with those give-ups (`times`): every order fixed, a linear program; then the orders
   free from that plan for a short time.
A repair (policy.py: more separation for the pairs a flight found too close) keeps the previous plan's
give-ups and orders, but those of the aircraft concerned, and plans step 2: tenths of a second where solving
anew took seconds; where they no longer fit, the caller solves anew.
"""

from __future__ import annotations

import numpy as np

from atc_torchrl.oracle import highs


def first_come(model: dict, cfg) -> tuple:
    """First come, first served at every zone (the order binaries fixed: an LP), then the full MILP from that
    plan -> (highs.Result, status)."""
    fix = np.array(list(model["fifo_y"].items())).reshape(-1, 2)
    cols, vals = fix[:, 0].astype(int), fix[:, 1]
    lo, hi = model["lo"].copy(), model["hi"].copy()
    lo[cols], hi[cols] = vals, vals
    opts = dict(time_limit=cfg.time_limit_s, node_limit=cfg.node_limit, gap=cfg.mip_gap)
    first = run(model, lo=lo, hi=hi, **opts)
    if not len(cols):  # no order to choose: first come, first served is the program
        return first, first.status
    best = run(model, start=first.x, **opts)
    if best.x is None:
        return first, "fifo" if first.x is not None else best.status
    return best, best.status


def overtakes(knots_s: list, knots_t: list, routes: np.ndarray, lost: np.ndarray, end: np.ndarray, sep: float,
              step_s: float = 6.0) -> list:
    """Slot pairs (i, j) of one route, not consecutive and not both given up, that the plan brings closer than
    sep in trail. The program keeps consecutive aircraft of a route in trail only (exact without give-ups);
    past a given-up pair, whose rows relax, a follower could overtake a kept aircraft (planner.py adds these
    pairs' rows and plans again)."""
    t = np.arange(min(kt[0] for kt in knots_t), max(kt[-1] for kt in knots_t), step_s)
    s = np.stack([np.interp(t, kt, ks) for ks, kt in zip(knots_s, knots_t)])  # [M, T]
    inside = (t[None] >= np.array([kt[0] for kt in knots_t])[:, None]) & (s < end[routes][:, None])
    out = []
    for r in np.unique(routes):
        idx = np.nonzero(routes == r)[0]
        gap = s[idx, None] - s[None, idx]  # [a, b, T]: leader a ahead of follower b
        close = ((gap < sep) & inside[idx, None] & inside[None, idx]).any(-1)
        a, b = np.nonzero(np.triu(close, 2))  # not consecutive: those have their rows
        out += [(int(idx[i]), int(idx[j])) for i, j in zip(a, b) if not (lost[idx[i]] and lost[idx[j]])]
    return out


def owners(nvar: int, t_cols: list, keyed: dict, r: np.ndarray, c: np.ndarray, nrows: int):
    """The last slot each column and row involves (the rolling horizon's windows): t_cols [M] each aircraft's
    time columns, keyed {column: slots it belongs to}; r, c: the matrix's (row, column) entries."""
    col = np.full(nvar, -1)
    for i, cols in enumerate(t_cols):
        col[cols] = i
    for v, slots in keyed.items():
        col[v] = max(slots)
    row = np.full(nrows, -1)
    np.maximum.at(row, r, col[c])
    return col, row


def run(model: dict, c=None, lo=None, hi=None, rows=None, start=None, **opts) -> highs.Result:
    """highs.solve on `model` (planner.py's dict) with another objective, bounds or a subset of rows."""
    a, rl, ru = model["a"], model["row_lb"], model["row_ub"]
    if rows is not None:
        a, rl, ru = a.tocsr()[rows].tocsc(), rl[rows], ru[rows]
    if c is None:  # the model's own objective: its absolute gap too (a count's search closes its own)
        opts.setdefault("abs_gap", model.get("abs_gap", 0.0))
    return highs.solve(c=model["c"] if c is None else c, integrality=model["integrality"],
                       lo=model["lo"] if lo is None else lo, hi=model["hi"] if hi is None else hi,
                       a=a, row_lb=rl, row_ub=ru, start=start, **opts)


def solve_windows(model: dict, c: np.ndarray, m: int, size: int, ahead: int, opts: dict):
    """Objective c over `model`, window by window: window k plans slots [0, end) (the rows of later ones left
    out, their columns fixed), `size` new aircraft and `ahead` more that the next window decides again; the
    orders of the pairs decided before it stay as chosen, every give-up and speed stays free (an aircraft can
    still be given up for a later one). The last window holds every row, so its solution is a feasible point
    of the whole program. -> its highs.Result, or None where a window finds nothing."""
    owner, row_owner = model["col_owner"], model["row_owner"]
    orders = np.zeros(len(c), bool)
    orders[list(model["ykeys"].values())] = True
    start, x = 0, None
    while True:
        end = min(m, start + size + ahead)
        lo, hi = model["lo"].copy(), model["hi"].copy()
        absent = owner >= end  # in no row: fixed (binaries at 0)
        lo[absent & (model["integrality"] > 0)] = 0.0
        hi[absent] = lo[absent]
        if x is not None:
            done = orders & (owner < start)
            lo[done] = hi[done] = np.round(x[done])
        res = run(model, c=np.where(absent, 0.0, c), lo=lo, hi=hi, rows=row_owner < end, **opts)
        if res.x is None or end == m:
            return res if res.x is not None else None
        x, start = res.x, start + size


def _fixed(model: dict, x: np.ndarray, cols):
    lo, hi = model["lo"].copy(), model["hi"].copy()
    lo[cols] = hi[cols] = np.round(x[cols])
    return lo, hi


def times(model: dict, x: np.ndarray, cfg) -> highs.Result:
    """Step 2 from a point x: its give-ups and orders fixed (a linear program), then the orders free from it
    for cfg.polish_time_s (the give-ups kept) -> the better; x's give-ups are kept either way."""
    lost = np.array(list(model["lost_col"].values()), dtype=int)
    lo, hi = _fixed(model, x, np.nonzero(model["integrality"] > 0)[0])
    fixed = run(model, lo=lo, hi=hi, time_limit=cfg.time_limit_s, node_limit=cfg.node_limit, gap=cfg.mip_gap)
    if fixed.x is None:
        return fixed
    lo, hi = _fixed(model, x, lost)
    free = run(model, lo=lo, hi=hi, start=fixed.x, time_limit=cfg.polish_time_s, node_limit=cfg.node_limit,
               gap=cfg.mip_gap)
    return free if free.x is not None and free.objective <= fixed.objective else fixed


def given_up(model: dict, m: int, cfg) -> tuple:
    """Steps 1 and 2 on `model` (planner.py's, with give-up binaries) -> (highs.Result, status of the count)."""
    lost = np.array(list(model["lost_col"].values()), dtype=int)
    count = np.zeros(len(model["c"]))
    count[lost] = 1.0
    best = run(model, c=count, time_limit=cfg.count_time_s, node_limit=cfg.count_node_limit, gap=0.0)
    status = best.status
    if status != "optimal" and (best.x is None or best.objective >= cfg.window_min_lost - 0.5):
        other = solve_windows(model, count, m, cfg.window, cfg.window_ahead,
                              dict(time_limit=cfg.window_time_s, node_limit=cfg.node_limit, gap=0.0))
        if other is not None and (best.x is None or other.objective < best.objective):
            best = other
        if best.x is not None:
            more = run(model, c=count, start=best.x, time_limit=cfg.count_more_s, node_limit=cfg.count_node_limit,
                       gap=0.0)
            if more.x is not None and more.objective <= best.objective:
                best, status = more, more.status
    if best.x is None:
        return best, status
    plan = times(model, best.x, cfg)
    return (plan, status) if plan.x is not None else (best, status)


def repair(model: dict, cfg, kept: dict) -> highs.Result | None:
    """A repaired plan from the previous one's decisions (kept: {"lost": [M] or None, "orders": {(i, j, zone):
    0 / 1}, "free": slots whose decisions are free}) -> the plan, or None where they no longer fit."""
    free, fix = kept["free"], []
    x = np.zeros(len(model["c"]))
    for i, col in model["lost_col"].items():
        x[col] = kept["lost"][i]
        if i not in free:
            fix.append(col)
    for key, col in model["ykeys"].items():
        if key in kept["orders"] and key[0] not in free and key[1] not in free:
            x[col] = kept["orders"][key]
            fix.append(col)
    lo, hi = _fixed(model, x, np.array(fix, dtype=int))
    res = run(model, lo=lo, hi=hi, time_limit=cfg.polish_time_s, node_limit=cfg.node_limit, gap=cfg.mip_gap)
    if res.x is None:
        return None
    plan = times(model, res.x, cfg)
    return plan if plan.x is not None else res
