"""Intruder selection on a hand-made picture of case B: the default and the paper's rules, the authors' range
and same-route limits, the closest-K cap and its overflow count, and a polyline route crossing another twice;
the features checked against independent hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.envs import features as F
from tests.env_helpers import SHORT, write_sector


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


