"""The environment's accounting (dones, masks, stats, partial resets) and separation (LOS, closest approach,
reward) over random-policy episodes of cases B and D, against brute-force references (tests/env_helpers.py),
plus the hand-placed crossing cases: continuous LOS between instants and the paper's instant-only mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.envs.separation import FAR, closest_approach
from tests.env_helpers import (
    ACC, DEC, HOLD, LOS_NM, PSI, RADIUS_NM, action_td, brute_min_distance, episodes, hold, paper_reward, record,
    write_sector,
)


# ---------------------------------------------------------------- 2. accounting over random-policy episodes


@pytest.fixture(scope="module", params=["remove", "continue"])
def rollout_b(request):
    return record("B", steps=300, seed=0, on_los=request.param)


@pytest.fixture(scope="module")
def rollout_d():
    return record("D", steps=300, seed=1)


def _check_accounting(env, td, before, after):
    m = env.m
    done = td["next", "done"].squeeze(-1)  # [E, T]
    assert (done.sum(-1) >= 1).all(), "every env must finish an episode for the test to mean anything"
    assert not td["next", "truncated"].any()
    assert torch.equal(td["next", "terminated"].squeeze(-1), done)
    # root done exactly when every aircraft of the episode has entered and left
    assert torch.equal(done, (after["entered"] & after["left"]).all(-1))

    adone = td["next", "agents", "done"].squeeze(-1)  # [E, T, M]
    assert torch.equal(adone, after["left"])
    assert torch.equal(td["next", "agents", "terminated"].squeeze(-1), adone)
    assert not (adone & ~after["entered"]).any(), "a slot not yet entered is never done"
    assert ((after["arrival"] <= after["t"].unsqueeze(-1)) | ~after["entered"]).all(), "entered before arrival"
    cont = ~done[:, :-1].unsqueeze(-1)  # consecutive steps of one episode
    assert not (adone[:, :-1] & ~adone[:, 1:] & cont).any(), "per-agent done must stay True within an episode"

    # masks are the active slots; inactive slots get exactly zero reward
    assert torch.equal(td["agents", "mask"], before["entered"] & ~before["left"])
    assert torch.equal(td["next", "agents", "mask"], after["entered"] & ~after["left"])
    reward = td["next", "agents", "reward"].squeeze(-1)
    assert (reward[~td["agents", "mask"]] == 0).all()
    assert torch.isfinite(reward).all()

    # every finished episode: each aircraft is exactly one success or one failure, stats agree
    changed = (td["agents", "mask"] & (td["agents", "action"] != HOLD)).sum(-1)  # [E, T]
    n_finished = 0
    for b in range(env.num_envs):
        for start, end in episodes(done[b]):
            n_finished += 1
            a, stats = after[b, end], td["next", "stats"][b, end]
            assert a["entered"].all() and a["left"].all()
            assert not (a["success"] & a["los"]).any()
            assert (a["success"] | a["los"]).all()
            assert int(stats["score"]) == int(a["success"].sum())
            assert int(stats["los_aircraft"]) == int(a["los"].sum())
            assert int(stats["score"]) + int(stats["los_aircraft"]) == m
            assert int(stats["aircraft"]) == m
            assert int(stats["steps"]) == int(a["t"]) == end - start + 1
            assert int(stats["speed_changes"]) == int(changed[b, start : end + 1].sum())
            assert int(stats["los_pairs"]) == int(a["los_pairs"].sum())
            assert int(stats["sector"]) == int(a["sector"])  # the episode's own sector (case D: one of three)
            assert int(before[b, start]["t"]) == 0
            # the slot order and the arrival steps are fixed for the whole episode
            for t in range(start, end + 1):
                assert torch.equal(before[b, t]["arrival"], before[b, start]["arrival"])
                assert torch.equal(after[b, t]["route"], before[b, start]["route"])
    assert n_finished >= 3

    # between steps nothing changes, except in the episode that was just reset
    for key in before.keys():
        keep = ~done[:, :-1]
        assert torch.equal(before[key][:, 1:][keep], after[key][:, :-1][keep]), key
    # carried observations: the next step's input is the previous step's output where nothing was reset
    for key in (("agents", "observation"), ("agents", "intruders"), ("agents", "done"), "done"):
        keep = ~done[:, :-1]
        assert torch.equal(td[key][:, 1:][keep], td["next", key][:, :-1][keep])

    # partial resets: the reset episode starts afresh, not done anywhere; the others carry on unchanged
    resets = 0
    for b, t in done[:, :-1].nonzero().tolist():
        resets += 1
        fresh, nxt = before[b, t + 1], td[b, t + 1]
        for key in ("done", "terminated", "truncated"):
            assert not nxt[key].any()
        assert not nxt["agents", "done"].any() and not nxt["agents", "terminated"].any()
        assert int(fresh["t"]) == 0 and not fresh["left"].any() and (fresh["s"] == 0).all()
        assert torch.equal(fresh["entered"], fresh["arrival"] == 0)
        assert torch.equal(nxt["agents", "mask"], fresh["entered"])
        assert int(fresh["speed_changes"]) == 0 and int(fresh["los_pairs"].sum()) == 0
        for c in range(env.num_envs):
            if c != b and not done[c, t]:
                for key in before.keys():
                    assert torch.equal(before[c, t + 1][key], after[c, t][key]), (c, key)
                assert torch.equal(td[c, t + 1]["agents", "observation"], td["next"][c, t]["agents", "observation"])
    assert resets >= 3


def test_accounting_random_episodes_case_b(rollout_b):
    _check_accounting(*rollout_b)


def test_accounting_random_episodes_case_d(rollout_d):
    env, td, before, after = rollout_d
    _check_accounting(*rollout_d)
    sectors = before["sector"]
    off = env.sectors.route_offset[sectors].unsqueeze(-1)
    n = env.sectors.num_routes[sectors].unsqueeze(-1)
    assert ((before["route"] >= off) & (before["route"] < off + n)).all(), "routes stay in the episode's sector"


def test_on_los_continue_keeps_aircraft_flying(rollout_b):
    env, td, before, after = rollout_b
    new_los = after["los"] & ~before["los"]
    assert new_los.any()
    if env.cfg.on_los == "remove":
        assert (after["left"][new_los]).all(), "an aircraft in LOS is removed at that step"
    else:
        # the aircraft flies on: it leaves only at its goal, never as a success
        s_end = env.sectors.length[after["route"]] - env.cfg.goal_radius_nm
        assert (after["s"][new_los & after["left"]] >= s_end[new_los & after["left"]]).all()
        assert not (after["left"] & ~before["left"] & (after["s"] < s_end)).any()
        assert not (after["success"] & after["los"]).any()


# ---------------------------------------------------------------- 3. LOS, closest approach and reward vs brute force


def _check_separation(env, td, before, after):
    m = env.m
    done = td["next", "done"].squeeze(-1)
    active0 = before["entered"] & ~before["left"]  # [E, T, M]: the aircraft that fly during each step
    # The positions: the observed ones are the state's (zero for inactive slots), and they lie on the route
    torch.testing.assert_close(td["agents", "position"], before["pos"] * active0.unsqueeze(-1))
    sec0 = env.sectors.sectors
    for b in range(env.num_envs):
        for t in range(0, td.shape[1], 7):
            st = after[b, t]
            sec = sec0[int(st["sector"])]
            off = int(env.sectors.route_offset[st["sector"]])
            for j in (active0[b, t]).nonzero().squeeze(-1).tolist():
                wp = sec.waypoints_xy[int(st["route"][j]) - off]  # straight two-point routes in A, B, C
                unit = (wp[1] - wp[0]) / np.linalg.norm(wp[1] - wp[0])
                np.testing.assert_allclose(st["pos"][j].numpy(), wp[0] + float(st["s"][j]) * unit, atol=2e-3)

    p0, p1 = before["pos"].numpy(), after["pos"].numpy()
    brute = brute_min_distance(p0, p1)  # [E, T, M, M]
    valid = (active0.unsqueeze(-1) & active0.unsqueeze(-2)).numpy() & ~np.eye(m, dtype=bool)
    ca = closest_approach(before["pos"].flatten(0, 1), after["pos"].flatten(0, 1), active0.flatten(0, 1).float())
    ca = ca.view(brute.shape).numpy()
    np.testing.assert_allclose(ca[valid], brute[valid], atol=1e-3)
    assert (ca[~valid] >= FAR).all()

    dmin = np.where(valid, brute, np.inf).min(-1)  # [E, T, M] closest intruder over the step
    act = active0.numpy()
    action = td["agents", "action"].numpy()
    expected = paper_reward(dmin) - PSI * (action != HOLD)
    reward = td["next", "agents", "reward"].squeeze(-1).numpy()
    near = (np.abs(dmin - LOS_NM) < 1e-3) | (np.abs(dmin - RADIUS_NM) < 1e-3)
    check = act & ~near
    np.testing.assert_allclose(reward[check], expected[check], atol=1e-5)
    assert ((dmin[act] >= LOS_NM) & (dmin[act] < RADIUS_NM)).any(), "no shaped rewards: test is vacuous"

    # LOS: an aircraft is flagged at the step where its closest approach falls under 3 nm
    los_after, los_before = after["los"].numpy(), before["los"].numpy()
    new_los = los_after & ~los_before
    under = act & (dmin < LOS_NM) & ~near
    assert (los_after[under]).all()
    assert not (new_los & act & (dmin >= LOS_NM) & ~near).any()
    assert not (new_los & ~act).any()
    assert new_los.sum() > 0, "no LOS in the rollout: test is vacuous"
    if env.cfg.on_los == "remove":
        assert (after["left"].numpy()[new_los]).all()

    # distinct LOS pairs of each finished episode vs the brute-force pairs
    pair_under = valid & (brute < LOS_NM)
    for b in range(env.num_envs):
        for start, end in episodes(done[b]):
            pairs = np.triu(pair_under[b, start : end + 1].any(0), 1)
            assert int(td["next", "stats", "los_pairs"][b, end]) == int(pairs.sum())
            np.testing.assert_array_equal(after[b, end]["los_pairs"].numpy() > 0, pairs)


@pytest.mark.parametrize("psi", [PSI, 0.25])
def test_speed_change_penalty_is_psi(psi):
    """Aircraft far apart (case B's route starts, 68-116 nm): the reward is exactly -psi for a speed change
    and 0 for hold, the paper's psi = 0.001 by default (the brute-force test above checks it at 1e-5 in traffic)."""
    env = make_env("B", num_envs=1, aircraft=3, **({} if psi == PSI else {"reward": {"psi": psi}}))
    env.reset()
    d = torch.cdist(env.state["pos"][0], env.state["pos"][0])
    assert env.active.all() and float(d[~torch.eye(3, dtype=torch.bool)].min()) > 6 * RADIUS_NM
    out = env.step(action_td(env, torch.tensor([[DEC, HOLD, ACC]])))["next"]
    torch.testing.assert_close(out["agents", "reward"].squeeze(-1), torch.tensor([[-psi, 0.0, -psi]]), rtol=0, atol=1e-7)
    assert int(out["stats", "speed_changes"]) == 2


def test_separation_vs_brute_force_case_b(rollout_b):
    _check_separation(*rollout_b)


def test_separation_vs_brute_force_case_d(rollout_d):
    _check_separation(*rollout_d)


def test_closest_approach_vs_brute_force_random_motions():
    g = torch.Generator().manual_seed(0)
    p0 = torch.rand(50, 5, 2, generator=g) * 20 - 10
    p1 = p0 + torch.rand(50, 5, 2, generator=g) * 6 - 3
    p1[:, 0] = p0[:, 0]  # a stationary aircraft
    p1[:, 2] = p0[:, 2] + (p1[:, 1] - p0[:, 1])  # moves parallel to aircraft 1: constant distance
    active = (torch.rand(50, 5, generator=g) > 0.2).float()
    ca = closest_approach(p0, p1, active).numpy()
    brute = brute_min_distance(p0.numpy(), p1.numpy())
    valid = (active.unsqueeze(-1) * active.unsqueeze(-2)).bool().numpy() & ~np.eye(5, dtype=bool)
    np.testing.assert_allclose(ca[valid], brute[valid], atol=1e-4)
    assert (ca[~valid] == FAR).all()
    both = valid[:, 1, 2]
    np.testing.assert_allclose(ca[both, 1, 2], np.linalg.norm((p0[:, 1] - p0[:, 2]).numpy(), axis=-1)[both], atol=1e-4)


@pytest.fixture
def crossing_sector(tmp_path):
    """Two routes crossing at ~90 deg near (40, -90)."""
    return write_sector(tmp_path, [[[40.0, -90.6], [40.0, -89.4]], [[39.5, -90.0], [40.5, -90.0]]])


def _fly_through_crossing(path, **kw):
    """Both aircraft half a step before the crossing: > 3 nm apart at both instants, ~0 nm in between."""
    env = make_env(path, num_envs=1, aircraft=2, step_s=60.0, arrival_min_s=60.0, arrival_max_s=120.0, **kw)
    env.reset()
    (c,) = env.sectors.sectors[0].crossings
    st = env.state
    assert st["entered"].all()
    ds = env.dynamics.tas_init * 60.0 / 3600.0  # nm flown in one 60 s step at constant speed
    st["s"][0] = torch.tensor([c.s_a - ds / 2, c.s_b - ds / 2])
    st["pos"][0] = env.sectors.locate(st["route"][0], st["s"][0])
    p_start = st["pos"][0].clone()
    out = env.step(hold(env))["next"]
    p_end = env.state["pos"][0]
    d_start, d_end = float((p_start[0] - p_start[1]).norm()), float((p_end[0] - p_end[1]).norm())
    return env, out, d_start, d_end


def test_continuous_los_between_instants(crossing_sector):
    env, out, d_start, d_end = _fly_through_crossing(crossing_sector)
    assert d_start > 4.0 and d_end > 4.0, "an instant-only check sees no LOS"
    assert env.state["los"].all()
    torch.testing.assert_close(out["agents", "reward"].squeeze(-1), torch.full((1, 2), -1.0))
    assert int(out["stats", "los_pairs"]) == 1 and int(out["stats", "los_aircraft"]) == 2
    assert int(out["stats", "score"]) == 0
    assert out["done"].all(), "both aircraft removed: the episode is over"


def test_instant_relevant_mode_misses_los_between_instants(crossing_sector):
    env, out, d_start, d_end = _fly_through_crossing(crossing_sector, los_mode="instant_relevant")
    assert not env.state["los"].any()
    assert int(out["stats", "los_pairs"]) == 0
    expected = float(paper_reward(d_end))  # nearest selected intruder at the decision instant
    torch.testing.assert_close(out["agents", "reward"].squeeze(-1), torch.full((1, 2), expected), atol=1e-5, rtol=0)
    assert not out["done"].any()


