"""The oracle (atc_torchrl/oracle/): its plan keeps the speed envelope and the separation, flown it loses no
aircraft where holding does, a density no plan can separate gives up the fewest aircraft (and no follower
overtakes a kept aircraft past them), a repair keeps the plan's decisions, and it is deterministic. Tiny
episodes (a few aircraft, no compile): a few seconds."""

import numpy as np
import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.errors import ConfigError
from atc_torchrl.evaluation.rollout import play
from atc_torchrl.models.baselines import ConstantPolicy
from atc_torchrl.models.registry import SCRIPTED
from atc_torchrl.oracle import OraclePolicy
from atc_torchrl.oracle.planner import plan_episode
from atc_torchrl.oracle.solve import overtakes


def _bound(env, **kw):
    policy = OraclePolicy(**kw)
    policy.bind_env(env)
    return policy


def _positions(policy, routes, knots_s, knots_t, times):
    """Each aircraft's planned position at `times` [T] (NaN outside its entry .. exit)."""
    out = np.full((len(routes), len(times), 2), np.nan)
    for i, (ks, kt) in enumerate(zip(knots_s, knots_t)):
        s = np.interp(times, kt, ks)
        inside = (times >= kt[0]) & (s < policy.geom.end[routes[i]])
        pos = policy.sectors.locate(torch.full((len(times),), int(routes[i])), torch.tensor(s, dtype=torch.float32))
        out[i, inside] = pos.numpy()[inside]
    return out


def test_plan_keeps_speed_envelope_and_separation():
    env = make_env(case="A", num_envs=1, aircraft=6, seed=3, compile=False, traffic=2)
    policy = _bound(env)
    env.reset()
    routes = env.state["route"][0].numpy()
    entry = env.state["arrival"][0].numpy() * env.cfg.step_s
    plan = plan_episode(policy.geom, policy.kin, policy.plan_cfg, env.cfg.los_nm, routes, entry)
    assert plan.status == "optimal" and not plan.lost.any()
    for ks, kt, t0 in zip(plan.knots_s, plan.knots_t, entry):
        assert kt[0] == pytest.approx(t0)
        v = np.diff(ks) / np.diff(kt) * 3600.0
        assert v.min() >= policy.kin.v_lo - 0.5 and v.max() <= policy.kin.v_hi + 0.5
    times = np.arange(0.0, max(kt[-1] for kt in plan.knots_t), 2.0)
    pos = _positions(policy, routes, plan.knots_s, plan.knots_t, times)
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    d[np.isnan(d)] = np.inf
    d[np.arange(len(routes)), np.arange(len(routes))] = np.inf
    assert d.min() >= env.cfg.los_nm + policy.plan_cfg.margin_nm - 0.05  # the plan's own separation


def test_flown_no_los_where_hold_loses_aircraft():
    stats = {}
    for name, policy in (("hold", ConstantPolicy(1)), ("oracle", OraclePolicy())):
        env = make_env(case="A", num_envs=1, aircraft=8, seed=3, compile=False)
        stats[name] = play(env, policy, 1, progress=False)
    assert stats["hold"]["score"][0] < 8
    assert stats["oracle"]["score"][0] == 8 and stats["oracle"]["los_aircraft"][0] == 0


def test_impossible_density_gives_up_the_fewest():
    """Two aircraft entering one route 12 s apart (1.2 nm) cannot be separated; a third one, on the crossing
    route, can: the plan gives up exactly the two."""
    env = make_env(case="A", num_envs=1, aircraft=3, compile=False)
    policy = _bound(env)
    plan = plan_episode(policy.geom, policy.kin, policy.plan_cfg, env.cfg.los_nm, np.array([0, 0, 1]),
                        np.array([0.0, 12.0, 0.0]))
    assert "gives up" in plan.status
    assert plan.lost.tolist() == [True, True, False]


def test_overtaking_past_given_up_aircraft_is_found_and_constrained():
    """The program keeps consecutive aircraft of a route in trail; past a given-up pair (its rows relaxed) a
    follower could run through a kept leader: overtakes() finds such pairs, which then get in-trail rows."""
    env = make_env(case="A", num_envs=1, aircraft=3, compile=False)
    policy = _bound(env)
    ks = [np.array([0.0, 100.0])] * 3
    kt = [np.array([0.0, 1000.0]), np.array([10.0, 900.0]), np.array([20.0, 500.0])]  # 2 overtakes 1 and 0
    routes, end = np.zeros(3, dtype=int), policy.geom.end
    assert overtakes(ks, kt, routes, np.array([False, True, True]), end, 3.0) == [(0, 2)]  # (1, 2): both lost
    assert overtakes(ks, kt, routes, np.array([True, True, True]), end, 3.0) == []
    args = (policy.geom, policy.kin, policy.plan_cfg, env.cfg.los_nm, routes, np.array([0.0, 100.0, 200.0]))
    assert plan_episode(*args, {(0, 2): 0.0}).rows > plan_episode(*args).rows


def test_repair_keeps_the_decisions():
    env = make_env(case="A", num_envs=1, aircraft=3, compile=False)
    policy = _bound(env)
    args = (policy.geom, policy.kin, policy.plan_cfg, env.cfg.los_nm, np.array([0, 0, 1]), np.array([0.0, 12.0, 0.0]))
    plan = plan_episode(*args)
    again = plan_episode(*args, {(0, 2): 1.0}, plan)
    assert again.status == "repaired, gives up" and again.lost.tolist() == plan.lost.tolist()


def test_deterministic_and_bound_to_the_env():
    env = make_env(case="C", num_envs=1, aircraft=6, seed=1, compile=False, traffic=3)
    env.reset()
    route, arrival = env.state["route"][0], env.state["arrival"][0]
    runs = [_bound(env).plan_one(route, arrival) for _ in range(2)]
    assert torch.equal(runs[0][0].actions, runs[1][0].actions)
    assert runs[0][2]["score"] == 6
    with pytest.raises(ConfigError, match="bind_env"):
        OraclePolicy()(env.reset())
    assert SCRIPTED["oracle"].simulator == "vector"


def test_the_schedule_objective_keeps_the_entry_speed_schedule():
    """PlanConfig(objective="schedule") (imitation's teacher): the same safety, no delay either way and fewer
    speed changes than the least-flight-time plan, which flies everyone fast (delay far below 0)."""
    from atc_torchrl.evaluation.metrics import controller_metrics
    from atc_torchrl.oracle.planner import PlanConfig

    out = {}
    for objective in ("time", "schedule"):
        env = make_env(case="C", num_envs=2, aircraft=6, seed=1, compile=False)
        raw = play(env, OraclePolicy(plan=PlanConfig(objective=objective)), 2, progress=False)
        out[objective] = (raw["score"], controller_metrics(raw))
    (score_t, time_), (score_s, sched) = out["time"], out["schedule"]
    assert score_s == score_t == [6, 6]
    assert abs(sched["delay_s_per_aircraft"]) < 5 and time_["delay_s_per_aircraft"] < -100
    assert sched["speed_changes_per_aircraft"] < time_["speed_changes_per_aircraft"] / 2
