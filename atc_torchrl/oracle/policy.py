"""The oracle as a policy: it plans each episode when it first sees it, from the environment's state (sector,
routes, arrival steps: the whole episode, in advance), and flies the plan.

Planning an episode (`plan_one`): the MILP of planner.py, flown offline (flight.py) on the simulator's exact
kinematics with the environment's separation check; pairs that came under the minimum get more margin and the
plan is solved again (`repairs` times at most); the best flight wins, always-hold among the candidates (so the
oracle never scores below holding on an episode it checked). The policy then replays that flight's advisories,
step by step, vectorised over episodes and aircraft; an aircraft found off the recorded flight (another
simulator, a state that differs) is tracked to the plan instead.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

from atc_torchrl.errors import ConfigError
from atc_torchrl.oracle.flight import TrackConfig, fly, knot_tensors, track
from atc_torchrl.oracle.geometry import SectorGeometry
from atc_torchrl.oracle.planner import Kin, PlanConfig, plan_episode
from atc_torchrl.sim.base import HOLD
from atc_torchrl.sim.vector import VectorKinematics


class OraclePolicy(TensorDictModuleBase):
    """Centralised offline planner (docs/oracle.md); needs `bind_env(env)` before the first reset.

    plan / track: PlanConfig / TrackConfig; repairs: re-plans after a flight with a loss of separation, each
    adding repair_nm to the separation of the pairs concerned; budget_s: planning CPU time per episode after which
    no repair starts; deviation_nm: an aircraft this far off its recorded flight is tracked instead."""

    def __init__(self, plan: PlanConfig = PlanConfig(), track: TrackConfig = TrackConfig(), repairs: int = 3,
                 repair_nm: float = 1.0, budget_s: float = 10.0, deviation_nm: float = 0.05):
        super().__init__()
        self.in_keys, self.out_keys = [("agents", "mask")], [("agents", "action")]
        self.plan_cfg, self.track_cfg = plan, track
        self.repairs, self.repair_nm, self.budget_s, self.deviation_nm = repairs, repair_nm, budget_s, deviation_nm
        self.env = None
        self.records = []  # one dict per episode planned: what the plan cost and what its flight scored

    def bind_env(self, env):
        """Read the sector set, dynamics and settings of `env` (an ATCEnv on the vector simulator)."""
        if getattr(env.sim, "name", None) != "vector":
            raise ConfigError(f"policy=oracle plans on the vector simulator's kinematics, not {env.sim.name}: "
                              "set env.simulator=vector")
        cfg, dyn = env.cfg, env.dynamics
        if cfg.advisory != "step" or cfg.advisory_min_interval_s > 0:  # (change_psi only scores: it plans alike)
            raise ConfigError(f"policy=oracle plans per-step advisories on the exact kinematics, not env.advisory="
                              f"{cfg.advisory} with env.advisory_min_interval_s={cfg.advisory_min_interval_s:g}: "
                              "leave env.advisory and env.advisory_min_interval_s out (step, 0)")
        self.env, self.step_s, self.los_nm, self.goal_nm = env, float(cfg.step_s), float(cfg.los_nm), float(cfg.goal_radius_nm)
        self.sectors = env.sectors.to("cpu")
        self.kinematics = VectorKinematics(dyn, cfg.step_s)
        self.v0 = float(dyn.tas_init)
        reach = dyn.tas_max * cfg.step_s / 3600.0  # an aircraft leaves up to one step past the goal radius
        self.geom = SectorGeometry(self.sectors, cfg.goal_radius_nm, reach, self.plan_cfg.grid_nm)
        self.kin = Kin(dyn.tas_min, dyn.tas_max, dyn.tas_init, dyn.rate_range_kts[0], self.plan_cfg.speed_margin_kt)
        e, m, steps = env.batch_size[0], cfg.aircraft, env.max_steps + 1
        self.actions = torch.full((e, steps, m), HOLD, dtype=torch.long)
        self.s_pred = torch.zeros(e, steps, m)
        self.knots = [None] * e
        self.keys = [None] * e

    def forward(self, td):
        if self.env is None:
            raise ConfigError("policy=oracle needs the environment's episodes: call policy.bind_env(env) before "
                              "the first reset (evaluation's play() does)")
        st = self.env.state
        t = st.get("t").cpu()
        for e in torch.nonzero(t == 0).flatten().tolist():
            key = (int(st["sector"][e]), tuple(st["route"][e].tolist()), tuple(st["arrival"][e].tolist()))
            if key != self.keys[e]:
                self._plan_env(e, st["route"][e].cpu(), st["arrival"][e].cpu())
                self.keys[e] = key
        e_idx = torch.arange(t.shape[0])
        tt = t.clamp(max=self.actions.shape[1] - 1)
        action = self.actions[e_idx, tt].clone()
        active = (st.get("entered") & ~st.get("left")).cpu()
        off = active & ((st.get("s").cpu() - self.s_pred[e_idx, tt]).abs() > self.deviation_nm)
        for e in torch.nonzero(off.any(-1)).flatten().tolist():  # off the recorded flight: track the plan
            ks, kt = self.knots[e]
            tnow = torch.full((ks.shape[0],), float(t[e]) * self.step_s, dtype=torch.float64)
            a = track(ks, kt, st["s"][e].cpu(), st["v"][e].cpu(), tnow, self.step_s, self.kinematics, self.track_cfg)
            action[e] = torch.where(off[e], a, action[e])
        td.set(self.out_keys[0], torch.where(active, action, HOLD).to(td.device))
        return td

    def _plan_env(self, e: int, route: torch.Tensor, arrival: torch.Tensor):
        flight, knots, record = self.plan_one(route, arrival)
        n = flight.actions.shape[0]
        self.actions[e].fill_(HOLD)
        self.actions[e, :n] = flight.actions.cpu()
        self.s_pred[e] = flight.s[-1].cpu()
        self.s_pred[e, :n] = flight.s.cpu()
        self.knots[e] = knots
        self.records.append(record)

    def plan_one(self, route: torch.Tensor, arrival: torch.Tensor):
        """Plan and check one episode (global routes and arrival steps [M]) -> (the flight to replay, its
        padded knots, a record: solve time, status, binaries, rows, repairs, the flight's and hold's scores)."""
        t0, cpu0 = time.perf_counter(), time.process_time()
        steps = self.actions.shape[1]
        fly_ = lambda plan: fly(self.sectors, self.kinematics, self.v0, route, arrival, self.step_s,  # noqa: E731
                                self.los_nm, self.goal_nm, steps, plan, self.track_cfg)
        best = best_knots = best_plan = hold = None
        routes, entry = route.numpy(), arrival.numpy().astype(float) * self.step_s
        margins, solve_s, tries, plan = {}, 0.0, 0, None
        for tries in range(1, self.repairs + 2):
            plan = plan_episode(self.geom, self.kin, self.plan_cfg, self.los_nm, routes, entry, margins, plan)
            solve_s += plan.solve_s
            k = max(len(s) for s in plan.knots_s) + 1
            knots = knot_tensors(plan.knots_s, plan.knots_t, k)
            flight = fly_(knots)
            if best is None or (flight.score, -flight.flight_time) > (best.score, -best.flight_time):
                best, best_knots, best_plan = flight, knots, plan
            bad = [(i, j) for i, j in flight.los_pairs if not (plan.lost[i] and plan.lost[j])]
            if not bad or (tries > 1 and time.process_time() - cpu0 > self.budget_s):  # one repair at least
                break
            margins = dict(plan.margins)  # with the in-trail pairs the planner added
            for p in bad:
                margins[p] = margins.get(p, 0.0) + self.repair_nm
        if best.score < len(routes):  # always-hold as a candidate: flown only when the plan lost aircraft
            hold = fly_(None)
        if hold is not None and hold.score > best.score:  # its knots, for the tracker, are the entry speed
            best, best_plan = hold, None
            best_knots = knot_tensors([np.array([0.0, 1e4])] * len(routes),
                                      [np.array([x, x + 1e4 * 3600 / self.v0]) for x in entry], 3)
        record = dict(status=(best_plan or plan).status, solve_s=round(solve_s, 3), plans=tries,
                      binaries=(best_plan or plan).binaries, rows=(best_plan or plan).rows,
                      given_up=int((best_plan or plan).lost.sum()), score=best.score,
                      hold_score=None if hold is None else hold.score,
                      used="plan" if best_plan is not None else "hold", wall_s=round(time.perf_counter() - t0, 3),
                      cpu_s=round(time.process_time() - cpu0, 3))
        return best, best_knots, record
