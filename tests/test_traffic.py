"""env.traffic: the arrival rate as a multiplier of the configured one, fixed or drawn per episode."""

import warnings

import pytest
import torch

from atc_torchrl.envs.atc_env import ATCEnv
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError
from atc_torchrl.sim.scenario import TrafficWarning


def arrivals(n=8, seed=0, **fields):
    env = ATCEnv(EnvConfig(compile=False, **fields), num_envs=n, seed=seed)
    env.reset()
    return env.state["arrival"].clone(), env.state["route"].clone(), env


def gaps_s(arrival, route, step_s=12.0):
    """Each episode's mean gap between successive arrivals on a route, in seconds."""
    out = []
    for a, r in zip(arrival, route):
        per = [a[r == k] for k in r.unique()]
        out.append(torch.cat([p.diff() for p in per if len(p) > 1]).float().mean() * step_s)
    return torch.stack(out)


def test_one_is_the_default_and_a_fixed_multiplier_is_the_scaled_gaps():
    a0, r0, e0 = arrivals()
    a1, r1, e1 = arrivals(traffic=1)
    assert torch.equal(a0, a1) and torch.equal(r0, r1) and e0.max_steps == e1.max_steps
    a2, r2, e2 = arrivals(traffic=2)
    a3, r3, e3 = arrivals(arrival_min_s=90.0, arrival_max_s=180.0)
    assert torch.equal(a2, a3) and torch.equal(r2, r3) and e2.max_steps == e3.max_steps
    assert gaps_s(a2, r2).mean() < 0.6 * gaps_s(a0, r0).mean()


def test_a_range_draws_each_episodes_density_within_it():
    a, r, env = arrivals(n=32, traffic=[1, 3])
    g = gaps_s(a, r)
    # 1x: 180-360 s gaps, 3x: 60-120 s; each episode's mean lies in between, and they spread
    assert (g > 50).all() and (g < 370).all()
    assert g.max() - g.min() > 60
    assert g.mean() < 200  # E[270 s / f] for f uniform in [1, 3] is 148 s; 1x is 270 s
    assert env.max_steps >= arrivals(traffic=1)[2].max_steps  # the sparsest episode still fits


def test_aircraft_per_hour_per_route_is_the_multiplier_in_the_users_unit():
    assert EnvConfig(traffic="40/h").traffic == pytest.approx(3.0)  # 1x = 3600 / 270 s = 13.3 an hour
    assert EnvConfig(traffic=["20/h", 3]).traffic == pytest.approx([1.5, 3.0])
    assert EnvConfig(traffic="40/h", arrival_min_s=90, arrival_max_s=180).traffic == pytest.approx(1.5)


@pytest.mark.parametrize("bad", ["abc", "x/h", "-5/h", -1, 0, [3, 1], [0, 2], [1, 2, 3]])
def test_a_bad_traffic_is_one_config_error_naming_the_fix(bad):
    with pytest.raises(ConfigError, match=r"env.traffic = .*env.traffic=\[1,3\]"):
        EnvConfig(traffic=bad)


def test_arrivals_under_one_step_are_refused():
    with pytest.raises(ConfigError, match="under one 12.0 s step"):
        EnvConfig(traffic=100)


def test_demand_over_a_routes_capacity_is_reported():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        arrivals(n=2, traffic=3)
        assert not [w for w in caught if issubclass(w.category, TrafficWarning)]
        arrivals(n=2, traffic=7)
    msg = [str(w.message) for w in caught if issubclass(w.category, TrafficWarning)]
    assert msg and "under the 3.0 nm minimum" in msg[0] and "aircraft/h per route" in msg[0]
