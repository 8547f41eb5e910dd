"""Property-based tests (hypothesis): kinematics, slots and arrivals over random seeds and action sequences.

Every property is checked on the simulator state snapshotted just before and just after each step, so
partial resets inside the batch are part of what is exercised.
"""

from __future__ import annotations

import functools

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


def test_gap_steps_of_the_paper():
    assert arrival_gap_steps(180.0, 360.0, 12.0) == (15, 30)
    env = make_env("C", num_envs=4, aircraft=30)
    env.reset()
    for b in range(4):
        arrival, route = env.state["arrival"][b], env.state["route"][b]
        for r in route.unique().tolist():
            gaps = arrival[route == r].diff()
            assert ((gaps >= 15) & (gaps <= 30)).all()
    assert env.state["arrival"].shape == (4, 30)


def test_case_d_draws_every_sector():
    env = make_env("D", num_envs=40, aircraft=4, seed=3, **SHORT)
    env.reset()
    assert set(env.state["sector"].tolist()) == {0, 1, 2}
    routes = env.sectors.num_routes[env.state["sector"]]
    assert torch.equal((env.state["arrival"] == 0).sum(-1), routes.clamp(max=4))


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
