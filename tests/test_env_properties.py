"""Property-based tests (hypothesis): kinematics, slots and arrivals over random seeds and action sequences.

Every property is checked on the simulator state snapshotted just before and just after each step, so
partial resets inside the batch are part of what is exercised.
"""

from __future__ import annotations

import functools

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from atc_torchrl import make_env
from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.envs import features as F
from atc_torchrl.sim.scenario import arrival_gap_steps, draw_arrivals

SHORT = dict(arrival_min_s=36.0, arrival_max_s=60.0)  # 3..5-step gaps
DEC, HOLD, ACC = 0, 1, 2
E, M = 2, 6
SETTINGS = dict(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.lru_cache(maxsize=None)
def _env(case: str, performance: str):
    env = make_env(case, num_envs=E, aircraft=M, performance=performance, **SHORT)
    snaps = []
    inner = env._step

    def _step(td):
        before = env.state.clone()
        out = inner(td)
        snaps.append((before, env.state.clone(), td.get(("agents", "action")).clone(), out.clone()))
        return out

    env._step = _step
    return env, snaps


def _actions(mode: str, step: int, g: torch.Generator) -> torch.Tensor:
    if mode == "random":
        return torch.randint(0, 3, (E, M), generator=g)
    if mode == "alternate":  # accelerate and decelerate in turn: speed reversals within a step
        return torch.full((E, M), ACC if step % 2 == 0 else DEC, dtype=torch.long)
    return torch.full((E, M), {"accelerate": ACC, "decelerate": DEC, "hold": HOLD}[mode], dtype=torch.long)


def _check_fresh_episode(env, st, b):
    """Arrival rules of case_studies.md on a newly drawn episode b of state `st`."""
    gmin, gmax = env.gap_min, env.gap_max
    arrival, route = st["arrival"][b], st["route"][b]
    sector = int(st["sector"][b])
    off, n = int(env.sectors.route_offset[sector]), int(env.sectors.num_routes[sector])
    assert arrival.shape == (M,) and int(st["t"][b]) == 0
    assert (arrival[1:] >= arrival[:-1]).all(), "slot order is arrival order"
    assert ((route >= off) & (route < off + n)).all()
    assert sorted(route[arrival == 0].tolist()) == list(range(off, off + min(n, M))), "one aircraft per route at t=0"
    for r in range(off, off + n):
        times = arrival[route == r]
        if times.numel() > 1:
            gaps = times[1:] - times[:-1]
            assert ((gaps >= gmin) & (gaps <= gmax)).all(), (r, times)
    assert torch.equal(st["entered"][b], arrival == 0) and not st["left"][b].any()
    assert (st["s"][b] == 0).all()


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1),
    action_seed=st.integers(0, 2**31 - 1),
    case=st.sampled_from(["B", "D"]),
    performance=st.sampled_from(["legacy", "openap"]),
    mode=st.sampled_from(["random", "random", "accelerate", "decelerate", "hold", "alternate"]),
    steps=st.integers(1, 110),
)
@example(seed=0, action_seed=0, case="B", performance="legacy", mode="random", steps=110)  # partial resets
def test_kinematics_and_slots(seed, action_seed, case, performance, mode, steps):
    env, snaps = _env(case, performance)
    dyn = env.dynamics
    dt = env.cfg.step_s
    rate_min, rate_max = dyn.rate_range_kts
    env.set_seed(seed)
    td = env.reset()
    for b in range(E):
        _check_fresh_episode(env, env.state, b)
    snaps.clear()
    g = torch.Generator().manual_seed(action_seed)
    for i in range(steps):
        td.set(("agents", "action"), _actions(mode, i, g))
        _, td = env.step_and_maybe_reset(td)
    eps = 1e-3
    for i, (before, after, action, out) in enumerate(snaps):
        active = before["entered"] & ~before["left"]
        # speed envelope, speed change rate, accelerations that the model can produce
        assert (after["v"] >= dyn.tas_min - eps).all() and (after["v"] <= dyn.tas_max + eps).all()
        dv = after["v"] - before["v"]
        assert (dv.abs() <= rate_max * dt + eps).all()
        assert (dv[active & (action == HOLD)] == 0).all() and (after["acc"][active & (action == HOLD)] == 0).all()
        assert (dv[active & (action == ACC)] >= 0).all() and (dv[active & (action == DEC)] <= 0).all()
        # ... and they act: accelerate / decelerate change the speed by at least the model's smallest rate over
        # the step, unless the target speed comes first (an env that flies every advisory as hold fails here)
        least = torch.full_like(dv, rate_min * dt)
        up, down = active & (action == ACC), active & (action == DEC)
        assert (dv[up] >= torch.minimum(least, dyn.tas_max - before["v"])[up] - eps).all()
        assert (-dv[down] >= torch.minimum(least, before["v"] - dyn.tas_min)[down] - eps).all()
        acc = after["acc"]
        if dyn.rate_profile:  # OpenAP: a speed-dependent rate, the same both ways
            legal = (acc == 0) | ((acc.abs() >= rate_min - 1e-4) & (acc.abs() <= rate_max + 1e-4))
        else:
            legal = (acc == 0) | (acc - dyn.accel_kts).abs().lt(1e-4) | (acc + dyn.decel_kts).abs().lt(1e-4)
        assert legal.all(), acc
        feat = out["agents", "observation"][..., F.OWN_ACCEL]
        assert (feat.abs() <= rate_max / F.ACCEL_SCALE_KTS + 1e-5).all()
        assert (feat.abs() <= 1.15).all()  # [-1, 1] for legacy; OpenAP reaches 0.561 m/s^2 (1.12)
        spd = out["agents", "observation"][..., F.OWN_SPEED]
        assert (spd >= -1e-5).all() and (spd <= 1 + 1e-5).all()
        # distance flown: never decreases, within the envelope for active aircraft, frozen otherwise
        ds = after["s"] - before["s"]
        assert (ds >= 0).all()
        assert (ds[active] >= dyn.tas_min * dt / 3600 - eps).all() and (ds[active] <= dyn.tas_max * dt / 3600 + eps).all()
        assert (ds[~active] == 0).all() and (after["v"][~active] == before["v"][~active]).all()
        # a slot holds one aircraft: arrival/route fixed, enters once at its arrival step, leaves once
        assert torch.equal(after["arrival"], before["arrival"]) and torch.equal(after["route"], before["route"])
        assert torch.equal(after["sector"], before["sector"]) and torch.equal(after["t"], before["t"] + 1)
        assert (after["entered"] >= before["entered"]).all() and (after["left"] >= before["left"]).all()
        entering = after["entered"] & ~before["entered"]
        assert torch.equal(entering, ~before["entered"] & (after["arrival"] == after["t"].unsqueeze(-1)))
        assert not (after["left"] & ~after["entered"]).any()
        assert not (after["left"] & ~before["left"] & ~active).any(), "only a flying aircraft can leave"
        assert (after["s"][entering] == 0).all()
        # the next step starts from this state, or (after a root done) from a fresh episode
        if i + 1 < len(snaps):
            nxt = snaps[i + 1][0]
            done = out["done"].squeeze(-1)
            for b in range(E):
                if done[b]:
                    _check_fresh_episode(env, nxt, b)
                    assert int(out["stats", "aircraft"][b]) == M
                    assert after["entered"][b].all() and after["left"][b].all()
                else:
                    assert torch.equal(nxt["arrival"][b], after["arrival"][b])
                    assert torch.equal(nxt["s"][b], after["s"][b])


@functools.lru_cache(maxsize=None)
def _num_routes(case):
    return SectorSet(resolve_case(case)).num_routes


@settings(max_examples=30, deadline=None)
@given(
    data=st.data(),
    aircraft=st.integers(1, 60),
    min_gap=st.integers(1, 20),
    extra=st.integers(0, 20),
    seed=st.integers(0, 2**31 - 1),
)
def test_draw_arrivals(data, aircraft, min_gap, extra, seed):
    max_gap = min_gap + extra
    source = data.draw(st.sampled_from(["D", "random"]))
    if source == "D":  # case D's sectors: 2, 3 and 3 routes, mixed in one batch
        nr = _num_routes("D")
        idx = data.draw(st.lists(st.integers(0, nr.numel() - 1), min_size=1, max_size=6))
        num_routes = nr[torch.tensor(idx)]
    else:
        num_routes = torch.tensor(data.draw(st.lists(st.integers(1, 5), min_size=1, max_size=6)))
    g = torch.Generator().manual_seed(seed)
    arrival, route = draw_arrivals(num_routes, aircraft, min_gap, max_gap, g)
    n = num_routes.numel()
    assert arrival.shape == (n, aircraft) and route.shape == (n, aircraft)
    for b in range(n):
        a, r, nr = arrival[b], route[b], int(num_routes[b])
        assert (r >= 0).all() and (r < nr).all()
        assert (a[1:] >= a[:-1]).all()
        tie = a[1:] == a[:-1]
        assert (r[1:][tie] > r[:-1][tie]).all(), "ties go to the lower route index"
        assert r[a == 0].tolist() == list(range(min(nr, aircraft))), "one aircraft per route at t = 0"
        last = {}
        for k in range(nr):
            times = a[r == k]
            if times.numel():
                assert int(times[0]) == 0
                gaps = times[1:] - times[:-1]
                assert ((gaps >= min_gap) & (gaps <= max_gap)).all()
                last[k] = int(times[-1])
        # the earliest `aircraft` arrivals are taken: route k's next arrival (<= last + max_gap) would
        # otherwise precede a taken one
        for k, t_k in last.items():
            for j, t_j in last.items():
                assert t_j <= t_k + max_gap, (k, j, last)
        assert set(last) == set(range(min(nr, aircraft)))


# Upper 0.1% points of the chi-square distribution (scipy.stats.chi2.isf(0.001, df); checked against scipy below
# when it is installed). The draws are seeded, so a correct scheduler passes every run; a biased one (an
# off-by-one that never draws the longest gap, a sector favoured 80/10/10) exceeds them many times over.
CHI2_CRITICAL_0001 = {2: 13.816, 15: 37.697}


def chi_square(counts, expected):
    counts, expected = torch.as_tensor(counts, dtype=torch.float64), torch.as_tensor(expected, dtype=torch.float64)
    return float(((counts - expected) ** 2 / expected).sum())


def test_chi_square_critical_values():
    chi2 = pytest.importorskip("scipy.stats").chi2
    for df, crit in CHI2_CRITICAL_0001.items():
        assert chi2.isf(0.001, df) == pytest.approx(crit, abs=1e-3)
    assert chi_square([10, 20, 30], [20, 20, 20]) == pytest.approx(10.0)


@pytest.mark.parametrize("arrival_s,gaps_expected", [((180.0, 360.0), (15, 30)), ((36.0, 60.0), (3, 5))])
def test_arrival_gaps_are_uniform_over_the_whole_range(arrival_s, gaps_expected):
    """Per-route inter-arrival times are uniform over gap_min..gap_max steps, both ends included (the
    paper's 3..6 min = 15..30 steps, and the tests' 3..5): over 400 case-C episodes of 30 aircraft both
    bounds occur and a chi-square test of uniformity passes.

    Only each route's first j gaps are counted, j the largest with routes * (1 + j * gap_max // gap_min) <=
    aircraft: those arrivals are among the episode's whatever the draws. Later ones are taken only while early
    enough, which favours short gaps (the scheduler keeps the earliest `aircraft` arrivals)."""
    assert arrival_gap_steps(*arrival_s, 12.0) == gaps_expected
    n, aircraft = 400, 30
    env = make_env("C", num_envs=n, aircraft=aircraft, seed=5, arrival_min_s=arrival_s[0],
                   arrival_max_s=arrival_s[1], compile=False)
    env.reset()
    gmin, gmax = env.gap_min, env.gap_max
    assert (gmin, gmax) == gaps_expected
    routes = 3
    j = max(k for k in range(1, aircraft) if routes * (1 + k * gmax // gmin) <= aircraft)
    arrival, route = env.state["arrival"], env.state["route"]
    assert arrival.shape == (n, aircraft)
    gaps = []
    for b in range(n):
        for r in range(routes):
            g = arrival[b][route[b] == r].diff()
            assert ((g >= gmin) & (g <= gmax)).all(), (b, r, g)  # every gap of the episode within bounds
            assert g.numel() >= j
            gaps.append(g[:j])
    gaps = torch.cat(gaps)
    counts = torch.bincount(gaps - gmin, minlength=gmax - gmin + 1)
    assert counts.numel() == gmax - gmin + 1
    assert counts[0] > 0 and counts[-1] > 0, f"both bounds must occur: counts {counts.tolist()}"
    expected = gaps.numel() / counts.numel()
    assert expected >= 100  # enough draws per value for the chi-square approximation and for power
    stat = chi_square(counts, torch.full_like(counts, expected, dtype=torch.float64))
    assert stat < CHI2_CRITICAL_0001[gmax - gmin], (stat, counts.tolist())


def test_case_d_draws_every_sector_equally_often():
    """Case D flies A, B or C, uniformly: 3000 episodes, chi-square test of the three frequencies."""
    n = 3000
    env = make_env("D", num_envs=n, aircraft=4, seed=3, compile=False, **SHORT)
    env.reset()
    counts = torch.bincount(env.state["sector"], minlength=3)
    assert counts.numel() == 3 and (counts > 0).all()
    stat = chi_square(counts, [n / 3] * 3)
    assert stat < CHI2_CRITICAL_0001[2], (stat, counts.tolist())
    routes = env.sectors.num_routes[env.state["sector"]]
    assert torch.equal((env.state["arrival"] == 0).sum(-1), routes.clamp(max=4))


@pytest.mark.parametrize("performance", ["legacy", "openap"])
def test_accelerate_and_decelerate_change_the_speed(performance):
    """From the initial speed, 3 steps (36 s) of accelerate / decelerate end at least 0.5 m/s^2 x 36 s =
    35.0 kt faster / slower than hold (both models' smallest rate; neither reaches its target that soon),
    and fly farther / shorter; hold keeps the initial speed."""
    env = make_env("B", num_envs=3, aircraft=3, performance=performance, **SHORT)  # env 0 holds, 1 slows, 2 speeds up
    dyn = env.dynamics
    env.reset()
    assert env.active.all()
    action = torch.tensor([HOLD, DEC, ACC]).view(3, 1).expand(3, 3)
    td = TensorDict({"agents": TensorDict({"action": action.clone()}, [3, 3])}, [3])
    for _ in range(3):
        env.step(td)
    v, s = env.state["v"], env.state["s"]
    least = 0.5 / (1852.0 / 3600.0) * 36.0  # kt (1 kt = 1852 m / 3600 s)
    assert least == pytest.approx(35.0, abs=0.02) and dyn.rate_range_kts[0] * 36.0 >= least - 1e-6
    torch.testing.assert_close(v[0], torch.full((3,), dyn.tas_init))
    assert (v[2] - v[0] >= least - 1e-3).all(), (v, least)
    assert (v[0] - v[1] >= least - 1e-3).all(), (v, least)
    assert (v[2] < dyn.tas_max).all() and (v[1] > dyn.tas_min).all()  # still accelerating / decelerating
    assert (s[2] > s[0]).all() and (s[0] > s[1]).all()


def test_hold_keeps_initial_speed_and_accelerate_reaches_the_target():
    env = make_env("B", num_envs=1, aircraft=3, **SHORT)
    dyn = env.dynamics
    td = env.reset()
    e, m = 1, 3

    def act(a):
        return TensorDict({"agents": TensorDict({"action": torch.full((e, m), a)}, [e, m])}, [e])

    env.step(td.update(act(HOLD)))
    torch.testing.assert_close(env.state["v"], torch.full((1, 3), dyn.tas_init))
    s0 = env.state["s"].clone()
    env.step(td.update(act(HOLD)))
    torch.testing.assert_close(env.state["s"] - s0, torch.full((1, 3), dyn.tas_init * 12 / 3600))
    # constant +0.5 m/s^2 (0.972 kt/s) until 346 kt CAS (~492.5 kt TAS at FL250), then constant
    for _ in range(30):
        env.step(td.update(act(ACC)))
    torch.testing.assert_close(env.state["v"], torch.full((1, 3), dyn.tas_max))
    assert abs(dyn.tas_max - 492.6) < 0.2 and abs(dyn.tas_min - 230.0) < 0.6
    env.step(td.update(act(DEC)))
    torch.testing.assert_close(env.state["v"], torch.full((1, 3), dyn.tas_max - dyn.decel_kts * 12))
    torch.testing.assert_close(env.state["acc"], torch.full((1, 3), -dyn.decel_kts))
