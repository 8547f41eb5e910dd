"""The TorchRL environment (atc_torchrl.envs.atc_env) against the contract of docs/reference/contracts.md and the
rules of docs/reference/case_studies.md, checked by independent (brute-force or hand-made) references.

Episodes are shrunk for speed: 6 aircraft and 3..5-step inter-arrival gaps (arrival 36..60 s), which also
crowds the routes so that random policies produce losses of separation and shaped rewards.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import yaml
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from atc_torchrl import make_env
from atc_torchrl.envs import features as F
from atc_torchrl.envs.separation import FAR, closest_approach
from atc_torchrl.errors import ConfigError

SHORT = dict(arrival_min_s=36.0, arrival_max_s=60.0)  # 3..5-step gaps: short, crowded episodes
DEC, HOLD, ACC = 0, 1, 2
PSI, ALPHA, DELTA, LOS_NM, RADIUS_NM = 0.001, 0.1, 0.05, 3.0, 10.0  # the paper's constants


# ---------------------------------------------------------------- helpers


def action_td(env, values):
    e, m = env.num_envs, env.m
    return TensorDict({"agents": TensorDict({"action": values.to(env.device)}, [e, m])}, [e], device=env.device)


def hold(env):
    return action_td(env, torch.full((env.num_envs, env.m), HOLD, dtype=torch.long))


class Recorder:
    """Wraps env._step to snapshot the simulator state just before and just after every step."""

    def __init__(self, env):
        self.before, self.after = [], []
        inner = env._step

        def _step(td):
            self.before.append(env.state.clone())
            out = inner(td)
            self.after.append(env.state.clone())
            return out

        env._step = _step

    def stacked(self):
        return torch.stack(self.before, 1), torch.stack(self.after, 1)  # [E, T]


def record(case="B", steps=300, seed=0, num_envs=3, aircraft=6, **kw):
    """A random-policy run of `steps` steps with partial resets inside the batch (step, step_mdp, maybe_reset:
    what step_and_maybe_reset does), every step's data cloned at once; returns (env, td [E, T], before, after).

    Cloned at once rather than through env.rollout: see test_step_output_does_not_alias_the_state.
    """
    env = make_env(case, num_envs=num_envs, aircraft=aircraft, seed=seed, **SHORT, **kw)
    rec = Recorder(env)
    g = torch.Generator().manual_seed(seed)
    td, data = env.reset().clone(), []
    for _ in range(steps):
        td.update(action_td(env, torch.randint(0, 3, (num_envs, aircraft), generator=g)))
        full = env.step(td).clone()
        data.append(full)
        nxt = step_mdp(full, reward_keys=env.reward_keys, done_keys=env.done_keys, action_keys=env.action_keys)
        td = env.maybe_reset(nxt).clone()
    before, after = rec.stacked()
    return env, torch.stack(data, 1), before, after


def paper_reward(d):
    """R(s) of the paper with d normalised by 10 nm (case_studies.md, "Reward")."""
    d = np.asarray(d, dtype=np.float64)
    return np.where(d < LOS_NM, -1.0, np.where(d < RADIUS_NM, -ALPHA + DELTA * d / RADIUS_NM, 0.0))


def brute_min_distance(p0, p1):
    """Minimum distance of every pair over a step, each aircraft moving linearly p0 -> p1 (float64).

    Samples 201 instants (endpoints included), then re-samples 201 instants around the best one (the
    distance of two linear motions is convex in time, so the minimum lies in that bracket).
    p0, p1: [..., M, 2] -> [..., M, M]
    """
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    lam = np.linspace(0.0, 1.0, 201)

    def dist_at(lmb):  # lmb [..., M, M, S]
        a = p0[..., :, None, None, :] + lmb[..., None] * (p1 - p0)[..., :, None, None, :]
        b = p0[..., None, :, None, :] + lmb[..., None] * (p1 - p0)[..., None, :, None, :]
        return np.linalg.norm(a - b, axis=-1)

    shape = p0.shape[:-1] + (p0.shape[-2],)
    coarse = dist_at(np.broadcast_to(lam, shape + lam.shape))
    i = coarse.argmin(-1)
    lo, hi = lam[np.maximum(i - 1, 0)], lam[np.minimum(i + 1, lam.size - 1)]
    fine = dist_at(lo[..., None] + (hi - lo)[..., None] * lam)
    return np.minimum(coarse.min(-1), fine.min(-1))


def episodes(done_row):
    """(start, end) step indices (end inclusive) of the finished episodes of one env's rollout row."""
    out, start = [], 0
    for t in done_row.nonzero().squeeze(-1).tolist():
        out.append((start, t))
        start = t + 1
    return out


def write_sector(tmp_path, routes, name="sector.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"routes": [{"name": f"R{i}", "waypoints": w} for i, w in enumerate(routes)]}))
    return str(path)


# ---------------------------------------------------------------- 1. specs


@pytest.mark.parametrize(
    "case,num_envs,kw",
    [
        ("A", 2, {}),
        ("B", 3, {}),
        ("C", 2, {}),
        ("D", 3, {}),
        ("B", 2, {"los_mode": "instant_relevant"}),
        ("B", 2, {"on_los": "continue"}),
        ("C", 2, {"performance": "openap"}),
        ("B", 2, {"max_intruders": 2}),  # the closest-K path
    ],
)
def test_check_env_specs(case, num_envs, kw):
    env = make_env(case, num_envs=num_envs, aircraft=5, **SHORT, **kw)
    check_env_specs(env)
    td = env.reset()
    m, k = 5, env.k
    assert td["agents", "observation"].shape == (num_envs, m, F.OWN_FEATURES)
    assert td["agents", "intruders"].shape == (num_envs, m, k, F.INT_FEATURES)
    assert td["agents", "intruder_mask"].shape == (num_envs, m, k) and td["agents", "intruder_mask"].dtype == torch.bool
    assert td["agents", "mask"].shape == (num_envs, m) and td["agents", "mask"].dtype == torch.bool
    assert td["agents", "position"].shape == (num_envs, m, 2)
    out = env.step(td.update(hold(env)))["next"]
    for key in ("reward", "done", "terminated"):
        assert out["agents", key].shape == (num_envs, m, 1)
    for key in ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft"):
        assert out["stats", key].shape == (num_envs,) and out["stats", key].dtype == torch.int64
    for key in ("observation", "intruders", "position", "reward"):
        assert torch.isfinite(out["agents", key]).all()


def test_reset_state_and_observation():
    env = make_env("D", num_envs=3, aircraft=6, **SHORT)
    td = env.reset()
    st = env.state
    assert (st["t"] == 0).all() and not st["left"].any() and not st["los"].any()
    assert torch.equal(st["entered"], st["arrival"] == 0)
    assert torch.equal(td["agents", "mask"], st["entered"])
    for key in ("done", "terminated", "truncated"):
        assert not td[key].any()
    assert not td["agents", "done"].any() and not td["agents", "terminated"].any()
    torch.testing.assert_close(st["v"], torch.full_like(st["v"], env.dynamics.tas_init))
    assert (st["s"] == 0).all()
    for b in range(3):
        sec = env.sectors.sectors[int(st["sector"][b])]
        off = int(env.sectors.route_offset[st["sector"][b]])
        assert int(st["entered"][b].sum()) == sec.num_routes  # one aircraft per route at t = 0
        for j in st["entered"][b].nonzero().squeeze(-1).tolist():
            start = sec.waypoints_xy[int(st["route"][b, j]) - off][0]
            np.testing.assert_allclose(td["agents", "position"][b, j].numpy(), start, atol=1e-4)
    # padding: inactive ownships and empty intruder entries are zeros, never NaN
    inactive = ~td["agents", "mask"]
    assert (td["agents", "observation"][inactive] == 0).all()
    assert (td["agents", "intruders"][~td["agents", "intruder_mask"]] == 0).all()
    assert (td["agents", "position"][inactive] == 0).all()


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


# ---------------------------------------------------------------- 4. intruder selection on a hand-made picture


def _picture(env):
    """Case B: R0 east->west and R1 west->east, both crossed at 90 deg by R2 north->south.

    slot 0: R2, 20 nm before the R1 crossing       slot 1: R2, 5 nm before the R1 crossing (15 nm ahead of 0)
    slot 2: R0, 25 nm before the R0 crossing       slot 3: R1, 5 nm past the R2 crossing (7.07 nm from slot 1)
    slot 4: R1, 5 nm before the R2 crossing        slot 5: not entered yet        slot 6: already left
    """
    sec = env.sectors.sectors[0]
    c02 = sec.crossings_between(0, 2)[0]
    c12 = sec.crossings_between(1, 2)[0]
    route = torch.tensor([[2, 2, 0, 1, 1, 0, 0]])
    s = torch.tensor([[c12.s_b - 20, c12.s_b - 5, c02.s_a - 25, c12.s_a + 5, c12.s_a - 5, 0.0, c02.s_a - 24]])
    st = env.state
    st["route"], st["s"] = route, s.float()
    st["entered"] = torch.tensor([[True, True, True, True, True, False, True]])
    st["left"] = torch.tensor([[False, False, False, False, False, False, True]])
    st["arrival"] = torch.tensor([[0, 0, 0, 3, 3, 900, 0]])
    st["t"] = torch.tensor([5])
    st["v"] = torch.tensor([[300.0, 320.0, 340.0, 360.0, 380.0, 400.0, 420.0]])
    st["acc"] = torch.tensor([[0.0, 0.5, -0.5, 0.9, -0.9, 0.0, 0.0]])
    st["pos"] = env.sectors.locate(route, st["s"])
    return sec, {"c02": c02, "c12": c12}


DEFAULT_SETS = {0: {1, 2, 4}, 1: {0, 2, 3, 4}, 2: {0, 1}, 3: {1, 4}, 4: {0, 1, 3}, 5: set(), 6: set()}
PAPER_SETS = {**DEFAULT_SETS, 1: {0, 2, 4}, 3: {4}}  # radius_nm = 0: the just-passed slot 3 is not seen


def _observe(env, count_overflow=True):
    st = env.state
    return env._observe(st["left"].unsqueeze(-1), torch.zeros(env.num_envs, 1, dtype=torch.bool), count_overflow=count_overflow)


def _identify(obs):
    """Map each filled intruder entry back to its slot through the per-aircraft features (unique here)."""
    own = obs["agents", "observation"][0]
    intr, mask = obs["agents", "intruders"][0], obs["agents", "intruder_mask"][0]
    sets, rows = {}, {}
    for o in range(own.shape[0]):
        sets[o], rows[o] = set(), {}
        for k in mask[o].nonzero().squeeze(-1).tolist():
            match = [j for j in range(own.shape[0]) if torch.allclose(own[j, :4], intr[o, k, :4], atol=1e-6)]
            assert len(match) == 1, (o, k, match)
            assert match[0] not in sets[o], "an intruder appears twice"
            sets[o].add(match[0])
            rows[o][match[0]] = intr[o, k]
    return sets, rows


def _hand_features(sec, route, s, v, acc):
    """Independent positions (start + s * direction) and the intruder features, divided by 100 nm."""
    starts = [w[0] for w in sec.waypoints_xy]
    dirs = [(w[1] - w[0]) / np.linalg.norm(w[1] - w[0]) for w in sec.waypoints_xy]
    pos = np.array([starts[r] + s_ * dirs[r] for r, s_ in zip(route, s)])

    def per_aircraft(j):
        return [
            (sec.route_length[route[j]] - s[j]) / 100.0,
            (v[j] - 230.0) / (492.6 - 230.0),
            acc[j] / 0.9719,
            route[j] / 10.0,
        ]

    def pair(o, i):
        d = np.linalg.norm(pos[o] - pos[i]) / 100.0
        if route[o] == route[i]:
            return [d, (s[i] - s[o]) / 100.0, 0.0]  # signed gap, intruder ahead > 0
        c = sec.crossings_between(route[o], route[i])[0]
        s_own, s_int = (c.s_a, c.s_b) if route[o] < route[i] else (c.s_b, c.s_a)
        return [d, (s_own - s[o]) / 100.0, (s_int - s[i]) / 100.0]

    return pos, per_aircraft, pair


def test_intruder_selection_default_rule():
    env = make_env("B", num_envs=1, aircraft=7, **SHORT)
    env.reset()
    sec, cross = _picture(env)
    obs = _observe(env)
    sets, rows = _identify(obs)
    assert sets == DEFAULT_SETS
    st = env.state
    route, s = st["route"][0].tolist(), st["s"][0].double().numpy()
    v, acc = st["v"][0].double().numpy(), st["acc"][0].double().numpy()
    pos, per_aircraft, pair = _hand_features(sec, route, s, v, acc)
    np.testing.assert_allclose(st["pos"][0, :5].numpy(), pos[:5], atol=1e-3)
    for o, found in rows.items():
        for i, row in found.items():
            np.testing.assert_allclose(row.numpy(), per_aircraft(i) + pair(o, i), atol=2e-5, err_msg=f"{o}<-{i}")
    # the documented geometry of the picture
    assert np.linalg.norm(pos[1] - pos[3]) == pytest.approx(math.hypot(5, 5), abs=0.05)
    assert rows[1][3][F.INT_INT_D_X] < 0 < rows[1][3][F.INT_OWN_D_X], "slot 3 has passed the crossing, slot 1 not"
    assert rows[0][1][F.INT_OWN_D_X] == pytest.approx(0.15, abs=1e-5) and rows[1][0][F.INT_OWN_D_X] == pytest.approx(-0.15, abs=1e-5)
    assert rows[0][1][F.INT_INT_D_X] == 0.0
    # ownship features and padding
    own = obs["agents", "observation"][0]
    for j in range(5):
        np.testing.assert_allclose(own[j].numpy(), per_aircraft(j) + [0.03], atol=2e-5)
    assert (own[5:] == 0).all()
    mask, intr = obs["agents", "intruder_mask"][0], obs["agents", "intruders"][0]
    assert mask.sum(-1).tolist() == [len(DEFAULT_SETS[o]) for o in range(7)]
    assert (intr[~mask] == 0).all() and (intr[mask].abs().sum(-1) > 0).all()
    assert torch.equal(obs["agents", "mask"][0], torch.tensor([True] * 5 + [False] * 2))
    assert (obs["agents", "position"][0, 5:] == 0).all()
    assert int(obs["stats", "intruder_overflow"]) == 0


def test_intruder_selection_paper_rule_and_limits():
    env = make_env("B", num_envs=1, aircraft=7, selection={"radius_nm": 0.0}, **SHORT)
    env.reset()
    _picture(env)
    assert _identify(_observe(env))[0] == PAPER_SETS
    # the authors' range limit (distances: 0-1 15 nm, 1-3 and 1-4 7.07 nm, 3-4 10 nm, 0-4 20.6 nm)
    env = make_env("B", num_envs=1, aircraft=7, selection={"radius_nm": 0.0, "range_nm": 12.0}, **SHORT)
    env.reset()
    _picture(env)
    assert _identify(_observe(env))[0] == {0: set(), 1: {4}, 2: set(), 3: {4}, 4: {1, 3}, 5: set(), 6: set()}
    # the authors' same-route cap, at 0: no same-route intruder at all
    env = make_env("B", num_envs=1, aircraft=7, selection={"radius_nm": 0.0, "same_route_max": 0}, **SHORT)
    env.reset()
    _picture(env)
    sets = _identify(_observe(env))[0]
    assert sets == {0: {2, 4}, 1: {2, 4}, 2: {0, 1}, 3: set(), 4: {0, 1}, 5: set(), 6: set()}


def test_intruder_cap_keeps_closest_and_counts_overflow():
    env = make_env("B", num_envs=1, aircraft=7, max_intruders=2, **SHORT)
    env.reset()
    sec, cross = _picture(env)
    obs = _observe(env)
    sets, rows = _identify(obs)
    pos = env.state["pos"][0]
    for o, full in DEFAULT_SETS.items():
        closest = sorted(full, key=lambda i: float((pos[o] - pos[i]).norm()))[:2]
        assert sets[o] == set(closest), o
    assert sets[1] == {3, 4} and sets[0] == {1, 4} and sets[4] == {1, 3}
    dropped = sum(max(len(v) - 2, 0) for v in DEFAULT_SETS.values())
    assert dropped == 4
    assert int(obs["stats", "intruder_overflow"]) == dropped
    assert int(_observe(env)["stats", "intruder_overflow"]) == 2 * dropped  # accumulates per observation
    mask = obs["agents", "intruder_mask"][0]
    assert mask.sum(-1).tolist() == [2, 2, 2, 2, 2, 0, 0]


def test_intruders_polyline_crossing_twice(tmp_path):
    """A zig-zag route crossing a straight one twice: the relevant crossing is the next one ahead of both."""
    path = write_sector(tmp_path, [[[40.0, -91.0], [40.0, -89.0]], [[39.8, -90.8], [40.2, -90.4], [39.8, -90.0]]])
    env = make_env(path, num_envs=1, aircraft=3, selection={"radius_nm": 0.0}, **SHORT)
    env.reset()
    sec = env.sectors.sectors[0]
    first, second = sec.crossings_between(0, 1)
    assert first.s_a < second.s_a and first.s_b < second.s_b
    st = env.state
    # slot 0 on R0 between the two crossings; slot 1 on R1 before its first crossing; slot 2 on R1 past both
    st["route"] = torch.tensor([[0, 1, 1]])
    st["s"] = torch.tensor([[0.5 * (first.s_a + second.s_a), first.s_b - 3.0, second.s_b + 2.0]])
    st["entered"], st["left"] = torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 3, dtype=torch.bool)
    st["pos"] = env.sectors.locate(st["route"], st["s"])
    obs = _observe(env)
    sets, rows = _identify(obs)
    assert sets[0] == {1} and sets[1] == {0, 2} and sets[2] == {1}
    s = st["s"][0].tolist()
    np.testing.assert_allclose(rows[0][1][F.INT_OWN_D_X :].numpy(), [(second.s_a - s[0]) / 100, (second.s_b - s[1]) / 100], atol=2e-5)
    np.testing.assert_allclose(rows[1][0][F.INT_OWN_D_X :].numpy(), [(second.s_b - s[1]) / 100, (second.s_a - s[0]) / 100], atol=2e-5)


# ---------------------------------------------------------------- 6. bad input


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"case": "Z"}, "case"),
        ({"aircraft": 0}, "aircraft"),
        ({"aircraft": -3}, "aircraft"),
        ({"aircraft": 2.5}, "aircraft"),
        ({"aircraft": True}, "aircraft"),
        ({"step_s": 0}, "step_s"),
        ({"step_s": -1}, "step_s"),
        ({"step_s": float("nan")}, "step_s"),
        ({"max_intruders": 0}, "max_intruders"),
        ({"bogus_key": 1}, "bogus_key"),
        ({"los_mode": "bogus"}, "los_mode"),
        ({"on_los": "explode"}, "on_los"),
        ({"num_envs": 0}, "num_envs"),
        ({"simulator": "xplane"}, "simulator"),
        ({"arrival_min_s": 400.0}, "arrival_min_s"),
        ({"arrival_min_s": 5.0, "arrival_max_s": 5.0}, "arrival_min_s"),
        ({"reward": {"psi": -1.0}}, "reward.psi"),
        ({"reward": {"gamma": 1.0}}, "gamma"),
        ({"selection": {"radius_nm": -1.0}}, "selection.radius_nm"),
        ({"selection": {"nearest": 3}}, "nearest"),
        ({"dynamics": {"accel_ms2": 0.0}}, "accel_ms2"),
        ({"dynamics": {"thrust": 1.0}}, "thrust"),
    ],
)
def test_bad_input_raises_config_error_naming_the_field(kwargs, field):
    kw = {"case": "B", "num_envs": 1, "aircraft": 3, **kwargs}
    with pytest.raises(ConfigError) as err:
        make_env(**kw)
    assert field in str(err.value)


def test_unknown_performance_model_raises_config_error():
    with pytest.raises(ConfigError, match="bogus"):
        make_env("B", aircraft=3, performance="bogus")


def test_unknown_performance_model_message_names_field():
    with pytest.raises(ConfigError, match="performance"):
        make_env("B", aircraft=3, performance="bogus")


@pytest.mark.parametrize(
    "routes,field",
    [
        ([[[40.0, -90.0]], [[39.5, -90.0], [40.5, -90.0]]], "routes[0].waypoints"),
        ([[[40.0, -90.6], [40.0, -89.4]], [[39.5, -90.0], [95.0, -90.0]]], "routes[1].waypoints[1]"),
    ],
)
def test_bad_sector_file(tmp_path, routes, field):
    path = write_sector(tmp_path, routes)
    with pytest.raises(ConfigError) as err:
        make_env(path, aircraft=3)
    assert field in str(err.value) and "sector.yaml" in str(err.value)
    if "95" in str(routes):
        assert "latitude" in str(err.value)


def test_missing_sector_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        make_env(str(tmp_path / "nope.yaml"), aircraft=3)


# ---------------------------------------------------------------- 7. determinism


def test_same_seed_same_rollout_different_seed_different_arrivals():
    def run(seed):
        env = make_env("B", num_envs=2, aircraft=4, seed=seed, **SHORT)
        torch.manual_seed(123)
        return env, env.rollout(150, break_when_any_done=False)

    env1, td1 = run(7)
    _, td2 = run(7)
    assert td1["next", "done"].any(), "the rollout should include a partial reset"
    assert (td1 == td2).all()
    env3 = make_env("B", num_envs=2, aircraft=4, seed=8, **SHORT)
    env1.set_seed(7)
    env1.reset()
    env3.set_seed(8)
    env3.reset()
    assert not torch.equal(env1.state["arrival"], env3.state["arrival"])
    # re-seeding reproduces the episode
    arrivals = env1.state["arrival"].clone()
    env1.set_seed(7)
    env1.reset()
    assert torch.equal(env1.state["arrival"], arrivals)


# ---------------------------------------------------------------- 8. device


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_rollout_matches_cpu(dev="cuda"):  # dev="cpu": a dry run of the logic without a GPU
    kw = dict(num_envs=2, aircraft=6, seed=0, **SHORT)
    cpu, gpu = make_env("C", **kw), make_env("C", device=dev, **kw)
    td_c = cpu.reset()
    gpu.reset()
    gpu.state = cpu.state.clone().to(dev)  # the two devices' generators differ: fly the same traffic
    td_g = gpu._observe(gpu.state["left"].unsqueeze(-1), torch.zeros(2, 1, dtype=torch.bool, device=dev), count_overflow=False)
    g = torch.Generator().manual_seed(0)
    for _ in range(40):
        a = torch.randint(0, 3, (2, 6), generator=g)
        out_c = cpu.step(td_c.update(action_td(cpu, a)))
        out_g = gpu.step(td_g.update(action_td(gpu, a)))
        for key in (("agents", "observation"), ("agents", "intruders"), ("agents", "position"), ("agents", "reward")):
            torch.testing.assert_close(out_g[("next",) + key].cpu(), out_c[("next",) + key], atol=1e-3, rtol=1e-4)
        for key in (("agents", "mask"), ("agents", "intruder_mask"), ("agents", "done"), ("done",)):
            assert torch.equal(out_g[("next",) + key].cpu(), out_c[("next",) + key])
        td_c, td_g = (step_mdp(o, reward_keys=cpu.reward_keys, done_keys=cpu.done_keys, action_keys=cpu.action_keys)
                      for o in (out_c.clone(), out_g.clone()))
    assert td_c["agents", "mask"].any()
    # the CUDA generator draws its own traffic (it differs from the CPU one), by the same rules
    gpu.reset()
    arrival, route = gpu.state["arrival"].cpu(), gpu.state["route"].cpu()
    assert (arrival.diff(dim=-1) >= 0).all() and ((arrival == 0).sum(-1) == 3).all()
    assert ((route >= 0) & (route < 3)).all()


# ---------------------------------------------------------------- regressions of bugs found and fixed


def test_instant_relevant_counts_every_los_pair():
    env = make_env("B", num_envs=1, aircraft=3, los_mode="instant_relevant",
                   selection={"same_route_max": 1, "radius_nm": 0.0})
    env.reset()
    st = env.state
    # one route: slot 1 is 2 nm behind slot 0 (its nearest), slot 2 is 1 nm ahead of slot 0 (slot 0's nearest)
    st["route"], st["s"] = torch.zeros(1, 3, dtype=torch.long), torch.tensor([[20.0, 18.0, 21.0]])
    st["entered"], st["arrival"] = torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 3, dtype=torch.long)
    st["pos"] = env.sectors.locate(st["route"], st["s"])
    out = env.step(hold(env))["next"]
    assert env.state["los"].all()  # every aircraft has its selected intruder within 3 nm
    assert int(out["stats", "los_pairs"]) == 2  # pairs (0, 1) and (0, 2); got 1


def test_truncation_ends_every_slot():
    env = make_env("B", num_envs=1, aircraft=6, **SHORT)
    env.reset()
    env.max_steps = 3
    for _ in range(3):
        out = env.step(hold(env))["next"]
    assert out["truncated"].all() and out["done"].all() and not out["terminated"].any()
    flying = out["agents", "mask"][0]
    assert flying.any()
    assert out["agents", "done"][0, flying].all()
    assert not out["agents", "terminated"][0, flying].any()


def test_overflow_counts_the_reset_observation():
    env = make_env("C", num_envs=1, aircraft=3, max_intruders=1)  # three routes, all crossing: 2 qualify each
    td = env.reset()
    assert td["agents", "intruder_mask"].sum(-1).tolist() == [[1, 1, 1]]
    out = env.step(td.update(hold(env)))["next"]
    # 3 dropped pairs in the reset observation + 3 in the first step's
    assert int(out["stats", "intruder_overflow"]) == 6


def test_initial_speed_within_commanded_range():
    """A slow initial speed is valid when "decelerate" commands a slower one: the aircraft start at it, and
    decelerating brings them down to the commanded floor and no further."""
    env = make_env("B", aircraft=3, dynamics={"cas_min_kt": 100.0, "cas_decel_target_kt": 110.0, "cas_init_kt": 120.0})
    dyn = env.dynamics
    assert dyn.cas(dyn.tas_min) == pytest.approx(110.0, abs=1e-6) and dyn.tas_min < dyn.tas_init < dyn.tas_max
    env.reset()
    assert env.active.all()  # case B's three routes: one aircraft each at t = 0
    torch.testing.assert_close(env.state["v"], torch.full_like(env.state["v"], dyn.tas_init))
    lowest = env.state["v"].clone()
    dec = action_td(env, torch.full((1, 3), DEC, dtype=torch.long))
    for _ in range(3):  # (tas_init - tas_min) / (0.972 kt/s * 12 s) < 2 steps
        env.step(dec)
        assert (env.state["v"] >= dyn.tas_min - 1e-3).all() and (env.state["v"] <= lowest).all()
        lowest = env.state["v"].clone()
    torch.testing.assert_close(env.state["v"], torch.full_like(env.state["v"], dyn.tas_min))


def test_initial_speed_below_commanded_range_is_a_config_error():
    """cas_init_kt under the "decelerate" target (156 kt) cannot be flown: one ConfigError naming the field."""
    with pytest.raises(ConfigError, match=r"cas_init_kt = 120") as err:
        make_env("B", aircraft=3, dynamics={"cas_min_kt": 100.0, "cas_init_kt": 120.0})
    assert "156" in str(err.value), err.value  # the reachable range it names starts at the decelerate target


def test_step_output_does_not_alias_the_state():
    env = make_env("B", num_envs=2, aircraft=4, **SHORT)
    rec = Recorder(env)
    torch.manual_seed(0)
    td = env.rollout(120, break_when_any_done=False)
    _, after = rec.stacked()
    assert after["left"].any(-1).any(-1).all()
    assert torch.equal(td["next", "agents", "done"].squeeze(-1), after["left"])


def test_step_and_maybe_reset_keeps_final_agent_done():
    env = make_env("B", num_envs=2, aircraft=4, **SHORT)
    g = torch.Generator().manual_seed(0)
    td, finished = env.reset(), 0
    for _ in range(150):
        td.update(action_td(env, torch.randint(0, 3, (2, 4), generator=g)))
        full, td = env.step_and_maybe_reset(td)
        done = full["next", "done"].squeeze(-1)
        if done.any():
            finished += 1
            assert full["next", "agents", "done"][done].all(), "every slot of a finished episode is done"
    assert finished


def test_observe_is_the_current_observation_without_side_effects():
    env = make_env("C", num_envs=2, aircraft=6, seed=3, compile=False, **SHORT)
    td = env.reset()
    for _ in range(20):
        td = env.step(td.update(hold(env)))["next"]
    overflow = env.state["intruder_overflow"].clone()
    obs = env.observe()
    for key in ("observation", "intruders", "intruder_mask", "mask", "position"):
        assert torch.equal(obs["agents", key], td["agents", key]), key
    assert torch.equal(env.state["intruder_overflow"], overflow)  # nothing counted twice


def test_freed_memory_is_kept_in_the_heap_only_for_large_batches(monkeypatch):
    """The heap setting is per process and costs a training process its memory (the update fragments the
    kept heap: an LSTM run grew to 13.5 GB): a 30-episode batch leaves glibc's defaults alone."""
    import atc_torchrl.envs.atc_env as atc_env

    calls = []
    monkeypatch.setattr(atc_env, "retain_freed_memory", lambda: calls.append(True))
    atc_env.make_env("A", num_envs=30, aircraft=4, compile=True)
    assert not calls
    atc_env.make_env("A", num_envs=atc_env.RETAIN_MIN_ENVS, aircraft=4, compile=True)
    assert calls == [True]
