"""The oracle's MILPs through HiGHS's own Python interface (highspy) rather than scipy's `milp`: it takes a
start solution (the first-come-first-served plan, an LP solved first), so the branch and bound begins with an
incumbent and the gap closes in a fraction of the time; scipy's wrapper cannot pass one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import highspy
import numpy as np
from scipy.sparse import sparray, spmatrix

_OK = {highspy.HighsModelStatus.kOptimal: "optimal"}


@dataclass
class Result:
    x: np.ndarray | None  # the best solution found (None: none)
    status: str  # "optimal", "limit" (a limit stopped it with an incumbent), "infeasible", "none"
    objective: float


def solve(c: np.ndarray, integrality: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: spmatrix | sparray,
          row_lb: np.ndarray, row_ub: np.ndarray, *, time_limit: float, node_limit: int, gap: float,
          start: np.ndarray | None = None) -> Result:
    """min c x over lo <= x <= hi, row_lb <= a x <= row_ub, x integer where integrality is 1; one thread
    (the benchmark runs one process per core), deterministic but for the wall-clock limit."""
    h = highspy.Highs()
    h.setOptionValue("output_flag", bool(os.environ.get("ATC_HIGHS_LOG")))
    h.setOptionValue("threads", 1)
    h.setOptionValue("time_limit", float(time_limit))
    h.setOptionValue("mip_max_nodes", int(node_limit))
    h.setOptionValue("mip_rel_gap", float(gap))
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
    h.run()
    ms = h.getModelStatus()
    info = h.getInfo()
    if info.primal_solution_status < 2:  # no feasible point
        return Result(None, "infeasible" if ms == highspy.HighsModelStatus.kInfeasible else "none", np.inf)
    x = np.asarray(h.getSolution().col_value)
    return Result(x, _OK.get(ms, "limit"), float(info.objective_function_value))
