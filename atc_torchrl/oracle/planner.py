"""The oracle's plan of one episode: every aircraft's passage times at knots along its route, a mixed-integer
program solved by HiGHS (highspy: oracle/highs.py; how, oracle/solve.py).

Variables: T[i, k], aircraft i's time (s) at knot k of its route (the entry fixed at its arrival step); the plan
is linear in between, so the time at any distance is a linear form of two variables. Constraints:
- speed: every stretch between knots flown within [v_min, v_max] of the plan (the envelope less a margin), and
  from the entry, where the aircraft flies its entry speed, no sooner / later than full acceleration /
  deceleration allows; consecutive stretches' paces (s/nm) differ by at most what the acceleration gives;
- separation: for every pair of aircraft and every conflict zone of their routes (geometry.py), the staircase
  of the order they pass in: fixed for two aircraft on one route (first in, first out: consecutive pairs only),
  a binary with big-M terms otherwise; pairs whose time windows rule out an order (or make it automatic) get
  no binary. Transitivity cuts: on one route, a follower never passes a zone before an aircraft its leader
  gave way to.
Objective: the total time flown (the least delay) plus LOST_WEIGHT per aircraft given up: a first program has
none; if it is infeasible (or nothing is found in its time limit), a second one lets aircraft be given up (a
binary each; a pair's constraints relax only when both are given up, as a loss of separation takes two).
A repair (the caller's flight lost separation) keeps the previous plan's decisions but for the pairs concerned.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix

from atc_torchrl.oracle import solve

SCHEDULE_GAP_S = 2.0  # the schedule objective's gap: s off schedule per aircraft (a relative gap cannot close near 0)
LOST_WEIGHT = 1.0e5  # s of total flight time one aircraft given up is worth: more than any plan's total delay
TRAIL_ROUNDS = 3  # plans of one call at most, adding the in-trail rows a plan with give-ups overtook


@dataclass(frozen=True)
class PlanConfig:
    """The plan's settings (the oracle's defaults, measured in docs/oracle.md)."""

    margin_nm: float = 0.6  # separation above los_nm in the plan (tracking error; the zone grid adds up to h)
    grid_nm: float = 0.4  # resolution of the conflict zones (geometry.py)
    speed_margin_kt: float = 0.0  # the plan flies within [tas_min + m, tas_max - m] (0: the targets, held exactly)
    accel_factor: float = 1.0  # pace change per nm: this times what the acceleration gives at the entry speed
    knot_nm: float = 15.0  # longest stretch between knots
    row_nm: float = 0.8  # zone staircase rows merged over this much of the first aircraft's path
    node_limit: int = 500  # HiGHS branch-and-bound nodes per solve (deterministic; the incumbent is kept)
    time_limit_s: float = 4.0  # and a CPU-time limit per solve (the incumbent is kept; the only non-determinism)
    mip_gap: float = 5e-3  # 0.5 %: ~10 s of flight time per aircraft; closing it further costs 2-5x the time
    # with aircraft given up (solve.py): the count's search, the rolling horizon where it is not proven, the
    # orders freed from a plan; all CPU seconds (highs.py)
    count_time_s: float = 2.0  # the fewest given up (its objective is a count: HiGHS stops once it proves it)
    count_more_s: float = 1.0  # and from the better of it and the windows' plan, where it was not proven
    count_node_limit: int = 20000
    window_min_lost: int = 5  # the windows run where the count gives up this many or more (fewer: seldom better)
    window: int = 15  # new aircraft a window
    window_ahead: int = 5  # and the later ones planned with them, decided again by the next window
    window_time_s: float = 0.8  # per window
    polish_time_s: float = 1.0  # the orders free (the give-ups fixed) from a plan; a repair's solve
    # beside the give-ups: "time", least flight time; "schedule", least |t - t_entry_speed| at the knots (few changes)
    objective: str = "time"


@dataclass
class Plan:
    """Knots (s nm, t s) of each aircraft [M][K_i], which aircraft the plan gives up, and the solve's record."""

    knots_s: list
    knots_t: list
    lost: np.ndarray
    status: str
    solve_s: float
    binaries: int
    rows: int
    decisions: dict | None = None  # {"lost": [M] (None: no give-ups), "orders": {(i, j, zone): 0/1}, "proven":
    # no plan keeps every aircraft}: what a repair keeps (solve.repair)
    margins: dict | None = None  # the pair margins it was planned with (the caller's and solve.overtakes')


class Kin:
    """The speed envelope the plan uses and the time to a distance from the entry (full acceleration to
    v_max, full deceleration to v_min), in s."""

    def __init__(self, tas_min, tas_max, tas_init, rate_kts, speed_margin):
        self.v_lo, self.v_hi, self.v0, self.a = tas_min + speed_margin, tas_max - speed_margin, tas_init, rate_kts

    def ramp_knots(self, parts: int = 4):
        """Distances (nm) at which full acceleration from the entry speed is 1/parts, 2/parts... done."""
        t = np.linspace(0, abs(self.v_hi - self.v0) / self.a, parts + 1)[1:]
        return (self.v0 * t + self.a * t * t / 2) / 3600.0

    def t_min(self, s):
        return self._t(np.asarray(s, dtype=float), self.v_hi, 1.0)

    def t_max(self, s):
        return self._t(np.asarray(s, dtype=float), self.v_lo, -1.0)

    def _t(self, s, v_end, sign):
        ramp = abs(v_end - self.v0) / self.a  # s to reach v_end
        d_ramp = (self.v0 + v_end) / 2 * ramp / 3600.0
        disc = np.maximum(self.v0 ** 2 + sign * 2 * self.a * 3600.0 * s, 0.0)
        t_in = (np.sqrt(disc) - self.v0) / (sign * self.a) if ramp > 0 else s * 3600 / self.v0
        return np.where(s <= d_ramp, t_in, ramp + (s - d_ramp) * 3600.0 / v_end)


def trail_rows(ks: np.ndarray, sep: float) -> np.ndarray:
    """Rows (X on the leader, Y on the follower) of in-trail separation on one route: at every knot p, the
    leader is past p + sep when the follower is at p, and past p when the follower is at p - sep. The plans are
    linear between knots, so the along-route gap is checked wherever it can be smallest."""
    end = ks[-1]
    a = [(min(p + sep, end), p) for p in ks]
    b = [(p, p - sep) for p in ks if p - sep >= 0]
    return np.array(sorted(set(a + b)))


def stretch_rows(rows: np.ndarray, kf: np.ndarray, ks: np.ndarray, sep: float, a0: float, a1: float,
                 off: float) -> np.ndarray:
    """A zone's rows (first ahead) with those of a shared stretch (the first's s in [a0, a1], the second's at
    s + off) replaced by in-trail rows at the knots of either: exact there, as the plans are linear between."""
    keep = rows[(rows[:, 0] < a0 + sep) | (rows[:, 0] > a1)]
    lo, hi = a0 + sep, a1
    trail = [(q, q + off - sep) for q in kf if lo <= q <= hi]
    trail += [(p - off + sep, p) for p in ks if lo <= p - off + sep <= hi]
    trail += [(lo, lo + off - sep), (hi, hi + off - sep)]
    return np.array(sorted(set(map(tuple, keep.tolist())) | set(trail)))


def merge_rows(rows: np.ndarray, width: float) -> np.ndarray:
    """Fewer, conservative staircase rows: each run of rows spanning at most `width` nm of X becomes one row
    (the run's last X, its first, smallest, Y)."""
    if len(rows) < 2 or width <= 0:
        return rows
    out, k = [], 0
    while k < len(rows):
        j = k
        while j + 1 < len(rows) and rows[j + 1, 0] - rows[k, 0] <= width:
            j += 1
        out.append((rows[j, 0], rows[k, 1]))
        k = j + 1
    return np.array(out)


def route_knots(geom, routes, base_sep: float, knot_nm: float, ramp=()) -> dict:
    """Knots of each global route of `routes`: the entry, along the acceleration from it (`ramp`), the exit,
    the zones' bounds, filled to knot_nm."""
    knots = {}
    for r in routes:
        pts = {0.0, float(geom.end[r]), float(geom.extent[r]), *(float(x) for x in ramp if x < geom.end[r])}
        for o in routes:
            if o != r:
                for z in geom.zones(r, o, base_sep):
                    pts.update(z.a_range)
        pts = np.array(sorted(pts))
        pts = pts[np.concatenate([[True], np.diff(pts) > 0.3])]  # knots closer than 0.3 nm merge
        pts[-1] = geom.extent[r]
        filled = [pts[0]]
        for p in pts[1:]:
            n = max(1, math.ceil((p - filled[-1]) / knot_nm))
            filled += list(np.linspace(filled[-1], p, n + 1)[1:])
        knots[r] = np.array(filled)
    return knots


class _Rows:
    """Sparse rows lb <= A x <= ub, built row by row."""

    def __init__(self):
        self.r, self.c, self.v, self.lb, self.ub = [], [], [], [], []

    def add(self, cols, vals, lb=-np.inf, ub=np.inf):
        n = len(self.lb)
        self.r += [n] * len(cols)
        self.c += list(cols)
        self.v += list(vals)
        self.lb.append(lb)
        self.ub.append(ub)

    def matrix(self, nvar):
        """(A, lb, ub), A column-wise: the layout HiGHS takes (highs.solve), built once for both solves."""
        a = coo_matrix((self.v, (self.r, self.c)), shape=(len(self.lb), nvar)).tocsc()
        return a, np.array(self.lb, dtype=float), np.array(self.ub, dtype=float)


def plan_episode(geom, kin: Kin, cfg: PlanConfig, los_nm: float, routes: np.ndarray, entry_s: np.ndarray,
                 pair_margin: dict | None = None, previous: Plan | None = None) -> Plan:
    """Plan one episode: `routes` [M] global route per slot (arrival order), `entry_s` [M] entry times (s).
    pair_margin: extra separation (nm) for slot pairs (i, j) that a previous plan's flight found too close
    (a pair of one route that is not consecutive gets in-trail rows); previous: that plan, whose give-ups and
    orders a repair keeps where they still fit (solve.py). A plan that gives up aircraft and overtakes in trail
    past them (solve.overtakes) is planned again with those pairs' rows (plan.margins has them)."""
    t0 = time.perf_counter()
    margins = dict(pair_margin or {})
    for _ in range(TRAIL_ROUNDS):
        plan = _plan(geom, kin, cfg, los_nm, routes, entry_s, margins, previous)
        if not plan.lost.any():
            break
        extra = [p for p in solve.overtakes(plan.knots_s, plan.knots_t, routes, plan.lost, geom.end,
                                            los_nm + cfg.margin_nm - 0.05) if p not in margins]
        if not extra:
            break
        margins.update(dict.fromkeys(extra, 0.0))
        previous = plan
    plan.solve_s, plan.margins = time.perf_counter() - t0, margins
    return plan


def _plan(geom, kin: Kin, cfg: PlanConfig, los_nm: float, routes: np.ndarray, entry_s: np.ndarray,
          pair_margin: dict, previous: Plan | None) -> Plan:
    t0 = time.perf_counter()
    m = len(routes)
    base = los_nm + cfg.margin_nm
    knots = route_knots(geom, sorted(set(routes.tolist())), base, cfg.knot_nm, kin.ramp_knots())
    off = np.concatenate([[0], np.cumsum([len(knots[r]) for r in routes])])
    nt = int(off[-1])

    def at(i, s):  # (columns, weights) of aircraft i's time at distance s (linear between knots)
        ks = knots[routes[i]]
        k = min(max(int(np.searchsorted(ks, s, side="right")) - 1, 0), len(ks) - 2)
        w = min(max(float((s - ks[k]) / (ks[k + 1] - ks[k])), 0.0), 1.0)
        if w < 1e-9 or w > 1.0 - 1e-9:  # at a knot: one column (no near-zero coefficient for HiGHS to drop)
            return [off[i] + k + round(w)], [1.0]
        return [off[i] + k, off[i] + k + 1], [1.0 - w, w]

    early = lambda i, s: entry_s[i] + kin.t_min(s)  # noqa: E731 (windows: the fastest / slowest arrival at s)
    late = lambda i, s: entry_s[i] + kin.t_max(s)  # noqa: E731

    # Separation: per pair and zone, the orders the windows leave possible.
    shared = None  # the shared stretches of the route pairs (tensors.py), when the sector set has them
    if hasattr(geom.sectors, "trail_a0"):
        shared = tuple(x.cpu().numpy() for x in (geom.sectors.trail_a0, geom.sectors.trail_a1, geom.sectors.trail_off))
    # (i, j, zone (-1: in trail), orders [(first, second, rows [n, 2] X on first / Y on second, possible by
    # the windows, big-M per row)], the first-come order)
    pairs = []
    last_on_route = {}
    for j in range(m):
        for i in range(j):
            ri, rj = int(routes[i]), int(routes[j])
            if ri == rj and last_on_route.get(ri) != i and (i, j) not in pair_margin:
                continue  # same route: consecutive pairs only (first in, first out; others where a plan overtook)
            sep = base + pair_margin.get((i, j), 0.0)
            if ri == rj:  # in trail: the leader i at least sep ahead at every knot of either (exact between)
                rows = trail_rows(knots[ri], sep)
                big = np.maximum(late(i, rows[:, 0]) - early(j, rows[:, 1]), 0.0) + 1.0
                pairs.append((i, j, -1, [(i, j, rows, True, big)], 0))
                continue
            for zi, z in enumerate(geom.zones(ri, rj, sep)):
                orders = []
                for first, second, rows in ((i, j, z.first_a), (j, i, z.first_b)):
                    rows = merge_rows(rows, cfg.row_nm)
                    rf, rs = int(routes[first]), int(routes[second])
                    if shared is not None and shared[1][rf, rs] >= 0:  # the shared stretch in trail, at knots
                        a0, a1, o = (float(x[rf, rs]) for x in shared)
                        rows = stretch_rows(rows, knots[rf], knots[rs], sep, a0, a1, o)
                    lf, es = late(first, rows[:, 0]), early(second, rows[:, 1])
                    if np.all(es >= lf):  # automatic: the second one cannot come near before the first is past
                        orders = None
                        break
                    possible = bool(np.all(late(second, rows[:, 1]) >= early(first, rows[:, 0])))
                    orders.append((first, second, rows, possible, np.maximum(lf - es, 0.0) + 1.0))
                if orders is not None:  # fifo: who goes first when the orders are fixed first come, first served
                    fifo = 0 if early(i, z.a_range[0]) <= early(j, z.b_range[0]) else 1
                    pairs.append((i, j, zi, orders, fifo))
        last_on_route[int(routes[j])] = j

    def build(allow_lost: bool):
        """The MILP (allow_lost: aircraft may be given up), and the first-come-first-served values of its
        order binaries; None when a pair has no possible order."""
        rows = _Rows()
        nvar = nt
        lost_col = {}
        if allow_lost:
            lost_col = {i: nvar + i for i in range(m)}
            nvar += m
        ybin, z_col, fifo_y = {}, {}, {}
        for i, j, zi, orders, first_in in pairs:
            live = [o for o in orders if o[3]]
            if allow_lost and not live:
                live = orders
            if not live:
                return None  # an impossible pair: this model cannot be feasible
            if allow_lost and (i, j) not in z_col:  # 1 only when both are given up: relaxes the pair's rows
                z_col[(i, j)] = nvar
                nvar += 1
            y = None
            if len(live) == 2:
                y = ybin[(i, j, zi)] = nvar
                fifo_y[y] = 1.0 if first_in == 0 else 0.0  # order n = 0 when y = 1
                nvar += 1
            for n, (first, second, xy, _, big) in enumerate(live):
                for (x, yy), mbig in zip(xy, big):
                    c2, w2 = at(second, yy)
                    c1, w1 = at(first, x)
                    cols, vals, lb = c2 + c1, w2 + [-w for w in w1], 0.0
                    if y is not None:  # order n = 0 when y = 1, n = 1 when y = 0
                        cols, vals = cols + [y], vals + [-mbig if n == 0 else mbig]
                        lb = -mbig if n == 0 else 0.0
                    if allow_lost:
                        cols, vals = cols + [z_col[(i, j)]], vals + [mbig]
                    rows.add(cols, vals, lb=lb)
        if allow_lost:
            for (i, j), zc in z_col.items():
                rows.add([zc, lost_col[i]], [1.0, -1.0], ub=0.0)
                rows.add([zc, lost_col[j]], [1.0, -1.0], ub=0.0)
        # Transitivity on a route: "a first vs b" implies "a's leader first vs b" (same zone, same separation).
        def first_expr(p, q, zi):  # "p passes zone zi before q" as (constant, column, coefficient), or None
            y = ybin.get((min(p, q), max(p, q), zi))
            return None if y is None else ((0.0, y, 1.0) if p < q else (1.0, y, -1.0))

        leader = {}
        for i in range(m):
            leader[i] = next((k for k in range(i - 1, -1, -1) if routes[k] == routes[i]), None)
        for (i, j, zi) in list(ybin):
            for a, b in ((i, j), (j, i)):
                lead = leader[a]
                if lead is None or routes[b] == routes[a] or (i, j) in pair_margin:
                    continue
                ea, el = first_expr(a, b, zi), first_expr(lead, b, zi)
                if el is None or (min(lead, b), max(lead, b)) in pair_margin:
                    continue
                # ea_const + ea_coef * ya <= el_const + el_coef * yl
                rows.add([ea[1], el[1]], [ea[2], -el[2]], ub=el[0] - ea[0])
        dev = []  # the schedule objective: one column per knot past the entry, >= |t - t_schedule|
        if cfg.objective == "schedule":
            for i in range(m):
                sched = entry_s[i] + knots[routes[i]] * 3600 / kin.v0
                for k in range(1, off[i + 1] - off[i]):
                    rows.add([off[i] + k, nvar], [1.0, -1.0], ub=sched[k])
                    rows.add([off[i] + k, nvar], [1.0, 1.0], lb=sched[k])
                    dev.append((i, nvar))
                    nvar += 1
        # Speed between knots, and the pace change between consecutive stretches.
        kappa = cfg.accel_factor * 3600.0 ** 2 * kin.a / kin.v0 ** 3  # (s/nm) per nm
        lo, hi = np.full(nvar, -np.inf), np.full(nvar, np.inf)
        for i in range(m):
            ks = knots[routes[i]]
            cols = np.arange(off[i], off[i + 1])
            lo[cols], hi[cols] = entry_s[i] + kin.t_min(ks), entry_s[i] + kin.t_max(ks)
            lo[cols[0]] = hi[cols[0]] = entry_s[i]
            d = np.diff(ks)
            for k in range(len(d)):
                rows.add([cols[k + 1], cols[k]], [1.0, -1.0], lb=d[k] * 3600 / kin.v_hi, ub=d[k] * 3600 / kin.v_lo)
            for k in range(len(d) - 1):
                lim = kappa * (d[k] + d[k + 1]) / 2
                rows.add([cols[k + 2], cols[k + 1], cols[k]], [1 / d[k + 1], -1 / d[k + 1] - 1 / d[k], 1 / d[k]],
                         lb=-lim, ub=lim)
        integrality = np.zeros(nvar)
        for v in list(ybin.values()) + list(lost_col.values()):
            integrality[v], lo[v], hi[v] = 1, 0.0, 1.0
        for v in z_col.values():
            lo[v], hi[v] = 0.0, 1.0
        c = np.zeros(nvar)
        for i, v in dev:  # each aircraft's deviations weighted alike, whatever its knots
            lo[v], c[v] = 0.0, 1.0 / (off[i + 1] - off[i] - 1)
        for i in range(m) if cfg.objective == "time" else ():  # each exit's time (between knots) less its entry
            cols, w = at(i, geom.end[routes[i]])
            c[cols] += w
        for v in lost_col.values():
            c[v] = LOST_WEIGHT
        a, row_lb, row_ub = rows.matrix(nvar)
        keyed = {v: k[:2] for k, v in ybin.items()} | {v: k for k, v in z_col.items()}
        keyed.update({v: (i,) for i, v in lost_col.items()} | {v: (i,) for i, v in dev})
        col_owner, row_owner = solve.owners(nvar, [np.arange(off[i], off[i + 1]) for i in range(m)], keyed,
                                            np.asarray(rows.r, dtype=int), np.asarray(rows.c, dtype=int), a.shape[0])
        return dict(c=c, integrality=integrality, lo=lo, hi=hi, a=a, row_lb=row_lb, row_ub=row_ub,
                    fifo_y=fifo_y, nbin=len(ybin) + len(lost_col), lost_col=lost_col, ykeys=ybin,
                    col_owner=col_owner, row_owner=row_owner, abs_gap=SCHEDULE_GAP_S * m if dev else 0.0)

    # A repair keeps the previous plan's decisions where they fit, but those of the aircraft whose margins
    # changed; else the MILP from the first-come-first-served plan, then the one with give-ups (solve.py).
    kept = None
    if previous is not None and previous.decisions is not None:
        changed = [p for p, v in pair_margin.items() if (previous.margins or {}).get(p) != v]
        kept = dict(previous.decisions, free={i for p in changed for i in p})
    out, status, proven = None, "infeasible", False
    for allow_lost in (False, True):
        if not allow_lost and kept is not None and kept["proven"]:
            continue  # proven infeasible without give-ups: more separation cannot help
        model = build(allow_lost)
        if model is None:
            proven = proven or not allow_lost
            continue
        res = None
        if kept is not None and (kept["lost"] is not None) == allow_lost:
            res, st = solve.repair(model, cfg, kept), "repaired"
        if res is None:
            res, st = solve.given_up(model, m, cfg) if allow_lost else solve.first_come(model, cfg)
        proven = proven or (not allow_lost and res.x is None and st == "infeasible")
        if res.x is not None:
            out, status = (res, model), st + (", gives up" if allow_lost else "")
            break
    if out is None:  # nothing found: fly the entry speed (the caller's flight shows what that gives)
        t = [entry_s[i] + knots[routes[i]] * 3600 / kin.v0 for i in range(m)]
        return Plan([knots[r] for r in routes], t, np.zeros(m, bool), "no plan", time.perf_counter() - t0, 0, 0)
    res, model = out
    nbin, nrows, lost_col = model["nbin"], model["a"].shape[0], model["lost_col"]
    x = res.x
    lost = np.array([x[lost_col[i]] > 0.5 for i in range(m)]) if lost_col else np.zeros(m, bool)
    t = [np.maximum.accumulate(x[off[i]:off[i + 1]]) for i in range(m)]
    decisions = dict(lost=lost.astype(float) if lost_col else None, orders={k: float(round(x[v])) for k, v in
                     model["ykeys"].items()}, proven=proven or (kept is not None and kept["proven"]))
    return Plan([knots[r] for r in routes], t, lost, status, time.perf_counter() - t0, nbin, nrows, decisions)
