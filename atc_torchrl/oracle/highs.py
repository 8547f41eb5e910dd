"""The oracle's MILPs through HiGHS's own Python interface (highspy) rather than scipy's `milp`: it takes a
start solution (the first-come-first-served plan, an LP solved first), so the branch and bound begins with an
incumbent and the gap closes in a fraction of the time; scipy's wrapper cannot pass one.

The time limit is CPU time of this process (HiGHS runs in it, one thread): HiGHS's own limit is wall clock,
so on a loaded machine (the benchmark beside training runs) a solve got a fraction of its time and its plan
gave up more aircraft. HiGHS's wall limit is set to the CPU limit times the recent ratio of wall to CPU time
(`_load`: checked inside its sub-MIP heuristics too), and its MIP interrupt callback stops it at the CPU limit.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import highspy
import numpy as np
from scipy.sparse import sparray, spmatrix

_OK = {highspy.HighsModelStatus.kOptimal: "optimal"}
WALL_FACTOR = 4.0  # the wall-clock limit is at most this many times the CPU limit
_load = [1.0]  # wall / CPU time of the recent solves (an exponential average; 1: the process had a core)


@dataclass
class Result:
    x: np.ndarray | None  # the best solution found (None: none)
    status: str  # "optimal", "limit" (a limit stopped it with an incumbent), "infeasible", "none"
    objective: float
    bound: float = -np.inf  # the branch and bound's dual bound (the objective where proven)


def solve(c: np.ndarray, integrality: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: spmatrix | sparray,
          row_lb: np.ndarray, row_ub: np.ndarray, *, time_limit: float, node_limit: int, gap: float,
          start: np.ndarray | None = None, abs_gap: float = 0.0) -> Result:
    """min c x over lo <= x <= hi, row_lb <= a x <= row_ub, x integer where integrality is 1; one thread
    (the benchmark runs one process per core), deterministic but for the time limit (CPU s of this process)."""
    h = highspy.Highs()
    h.setOptionValue("output_flag", bool(os.environ.get("ATC_HIGHS_LOG")))
    h.setOptionValue("threads", 1)
    h.setOptionValue("time_limit", float(time_limit) * _load[0] + 0.05)
    h.setOptionValue("mip_max_nodes", int(node_limit))
    h.setOptionValue("mip_rel_gap", float(gap))
    if abs_gap > 0:  # an objective near 0 (the schedule's) cannot close a relative gap
        h.setOptionValue("mip_abs_gap", float(abs_gap))
    inf = highspy.kHighsInf
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = len(c), a.shape[0]
    lp.col_cost_ = c.astype(float)
    lp.col_lower_ = np.where(np.isfinite(lo), lo, -inf)
    lp.col_upper_ = np.where(np.isfinite(hi), hi, inf)
    lp.row_lower_ = np.where(np.isfinite(row_lb), row_lb, -inf)
    lp.row_upper_ = np.where(np.isfinite(row_ub), row_ub, inf)
    a = a.tocsc()  # a no-op for the planner's matrices, which are built column-wise
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = a.indptr.astype(np.int32)
    lp.a_matrix_.index_ = a.indices.astype(np.int32)
    lp.a_matrix_.value_ = a.data.astype(float)
    if integrality.any():
        lp.integrality_ = [highspy.HighsVarType.kInteger if v else highspy.HighsVarType.kContinuous
                           for v in integrality]
    h.passModel(lp)
    if start is not None:
        sol = highspy.HighsSolution()
        sol.col_value = list(map(float, start))
        sol.value_valid = True
        h.setSolution(sol)
    cpu0 = time.process_time()

    def cpu_limit(event):
        if time.process_time() - cpu0 > time_limit:
            event.interrupt()

    h.cbMipInterrupt += cpu_limit
    wall0 = time.perf_counter()
    h.run()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    if wall > 0.2:
        _load[0] = min(max(0.5 * _load[0] + 0.5 * wall / max(cpu, 1e-3), 1.0), WALL_FACTOR)
    ms = h.getModelStatus()
    info = h.getInfo()
    if info.primal_solution_status < 2:  # no feasible point
        return Result(None, "infeasible" if ms == highspy.HighsModelStatus.kInfeasible else "none", np.inf)
    x = np.asarray(h.getSolution().col_value)
    bound = float(info.mip_dual_bound) if integrality.any() else float(info.objective_function_value)
    return Result(x, _OK.get(ms, "limit"), float(info.objective_function_value), bound)
