"""Merges, diverges and capacity: in-trail features after a join (the merge point a crossing before it), a
diverge as one arrival stream, the rule scheduler on a merge, A/B/C unchanged, the demand report."""

from __future__ import annotations

import warnings

import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.envs import features as F
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.models.rules import RulesPolicy
from atc_torchrl.sim.capacity import capacity_lines, demand_report
from atc_torchrl.sim.scenario import TrafficWarning
from tests.env_helpers import SHORT, hold, write_sector

# R0 due east 90 nm; R1 from the north-west joins it at lon 0.75 (both ~45 nm from their starts, 45 deg) and
# flies its last 45 nm with it.
MERGE = [[[0, 0], [0, 0.75], [0, 1.5]], [[0.53, 0.22], [0, 0.75], [0, 1.5]]]
# R0 and R1 leave from one point, fly 30 nm together, then split (R1 to the south-east); R2 crosses R0.
DIVERGE = [[[0, 0], [0, 0.5], [0, 1.2]], [[0, 0], [0, 0.5], [-0.5, 0.9]], [[0.5, 1.0], [-0.5, 1.0]]]
# four routes from the west join at lon 1.5 and share the last 90 nm
FUNNEL = [[[lat, 0.3], [0, 1.5], [0, 3.0]] for lat in (-0.8, -0.3, 0.3, 0.8)]


@pytest.fixture(scope="module")
def merge_case(tmp_path_factory):
    return write_sector(tmp_path_factory.mktemp("merge"), MERGE)


@pytest.fixture(scope="module")
def diverge_case(tmp_path_factory):
    return write_sector(tmp_path_factory.mktemp("diverge"), DIVERGE)


def _place(env, route, s, v=None):
    """Every slot active on `route` at distance `s` (one episode), speeds v (default 365 kt)."""
    st, n = env.state, len(route)
    st["route"], st["s"] = torch.tensor([route]), torch.tensor([s], dtype=torch.float32)
    st["entered"], st["left"] = torch.ones(1, n, dtype=torch.bool), torch.zeros(1, n, dtype=torch.bool)
    st["v"] = torch.tensor([v or [365.0] * n])
    st["pos"] = env.sectors.locate(st["route"], st["s"])
    return env.observe()


def _entry(obs, o, feature_of):
    """Ownship o's intruder row whose d_goal feature matches slot `feature_of`'s (unique here)."""
    own, intr = obs["agents", "observation"][0], obs["agents", "intruders"][0, o]
    mask = obs["agents", "intruder_mask"][0, o]
    rows = [k for k in mask.nonzero().squeeze(-1).tolist() if torch.allclose(intr[k, :3], own[feature_of, :3])]
    assert len(rows) == 1, rows
    return intr[rows[0]]


@pytest.mark.parametrize("same_route_max", [None, 1])
def test_after_the_join_the_other_routes_aircraft_are_in_trail(merge_case, same_route_max):
    env = make_env(merge_case, num_envs=1, aircraft=5, compile=False, selection={"same_route_max": same_route_max})
    sh = env.sectors.sectors[0].shared[0]
    off = sh.b0 - sh.a0
    # slot 0: R0 30 nm past the join; slot 1: R1 10 nm behind it (inside the stretch); slot 4: R0 25 nm behind 0
    # slot 2: R1 25 nm before the join; slot 3: R0 20 nm before it (both still apart: a crossing)
    s = [sh.a0 + 30, sh.b0 + 20, sh.b0 - 25, sh.a0 - 20, sh.a0 + 5]
    obs = _place(env, [0, 1, 1, 0, 0], s)
    lead = _entry(obs, 1, 0)  # ownship R1 behind the R0 leader
    assert lead[F.INT_OWN_D_X] * 100 == pytest.approx(10.0, abs=1e-3)
    assert lead[F.INT_INT_D_X] == 0.0
    assert lead[F.INT_ROUTE] == obs["agents", "observation"][0, 1, F.OWN_ROUTE] == pytest.approx(0.1)
    follower = _entry(obs, 0, 1)  # and the leader sees it behind, as on its own route
    assert follower[F.INT_OWN_D_X] * 100 == pytest.approx(-10.0, abs=1e-3) and follower[F.INT_ROUTE] == 0.0
    # before the join: the merge point is the crossing ahead of both, the route feature the intruder's own
    cross = _entry(obs, 2, 3)
    assert cross[F.INT_OWN_D_X] * 100 == pytest.approx(25.0, abs=1e-3)
    assert cross[F.INT_INT_D_X] * 100 == pytest.approx(20.0, abs=1e-3)
    assert cross[F.INT_ROUTE] == 0.0 and obs["agents", "observation"][0, 2, F.OWN_ROUTE] == pytest.approx(0.1)
    # slot 1 sees 0 and 4 (R0, in the stretch) and 2 (behind it on R1); the authors' same-route cap counts the
    # in-trail aircraft as same-route ones: then it keeps only its closest, 0
    assert obs["agents", "intruder_mask"][0, 1].sum() == (1 if same_route_max else 3)
    assert abs(off) < 1.0


def test_the_rules_keep_a_merge_apart_better_than_always_hold(merge_case):
    def play(policy):
        env = make_env(merge_case, num_envs=4, aircraft=8, seed=2, compile=False)
        td = env.reset()
        for _ in range(env.max_steps):
            td = env.step(policy(td) if policy else td.update(hold(env)))
            if td["next", "done"].all():
                return td["next", "stats", "score"].sum().item(), td["next", "stats", "los_aircraft"].sum().item()
            td = td["next"]
        raise AssertionError("episodes did not end")

    rules, held = play(RulesPolicy()), play(None)
    assert held[1] > 0  # the first aircraft of both routes reach the join together
    assert rules[1] < held[1] and rules[0] > held[0]


def test_a_diverge_is_one_stream_whose_aircraft_take_a_branch(diverge_case):
    env = make_env(diverge_case, num_envs=64, aircraft=12, seed=1, compile=False, **SHORT)
    env.reset()
    arrival, route = env.state["arrival"], env.state["route"]
    shared = route <= 1  # the stream R0 / R1
    for a, sh in zip(arrival, shared):
        t = a[sh]
        assert t.unique().numel() == t.numel()  # never two of the stream entering at once
        assert (t.diff() >= env.gap_min).all()
    assert (arrival[shared] == 0).sum() == 64 and (arrival[~shared] == 0).sum() == 64  # one per stream at 0
    frac = (route[shared] == 1).float().mean()
    assert 0.4 < frac < 0.6  # branches drawn uniformly
    assert (route[~shared] == 2).all()


def test_a_stream_of_one_route_draws_what_it_always_did():
    """The diverge path on a sector without one (streams = routes) draws the same first episodes."""
    env = make_env("B", num_envs=16, aircraft=10, seed=4, compile=False)
    env.reset()
    plain = env.state["arrival"].clone(), env.state["route"].clone()
    env = make_env("B", num_envs=16, aircraft=10, seed=4, compile=False)
    env.sectors.has_diverge = True
    env.reset()
    assert torch.equal(plain[0], env.state["arrival"]) and torch.equal(plain[1], env.state["route"])


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_sectors_without_a_shared_stretch_observe_as_before(case):
    """A/B/C skip the in-trail terms; forced on, they change nothing (no pair is inside a stretch)."""
    def run(force):
        env = make_env(case, num_envs=3, aircraft=8, seed=7, compile=False, **SHORT)
        assert env.sectors.has_shared is False
        env.sectors.has_shared = force
        td, out = env.reset(), []
        g = torch.Generator().manual_seed(0)
        for _ in range(40):
            td["agents", "action"] = torch.randint(0, 3, (3, 8), generator=g)
            td = env.step_and_maybe_reset(td)[1]
            out.append(td.select(("agents", "observation"), ("agents", "intruders"), ("agents", "intruder_mask")))
        return torch.stack(out)

    assert (run(False) == run(True)).all()


def test_demand_over_a_merge_and_a_crossing_is_reported(tmp_path):
    cfg = EnvConfig()
    funnel_case = write_sector(tmp_path, FUNNEL, "funnel.yaml")
    funnel = SectorSet(resolve_case(funnel_case))
    assert demand_report(funnel, cfg, 1.0) == []  # 4 x 13.3 aircraft/h of 121.6 in trail
    lines = demand_report(funnel, cfg, 3.0)
    assert len(lines) == 1 and "R0 + R1 + R2 + R3 fly a shared stretch" in lines[0]
    assert "160.0 aircraft/h" in lines[0] and "in-trail capacity of 121.6 aircraft/h" in lines[0]
    merge = SectorSet(resolve_case(write_sector(tmp_path, MERGE, "merge.yaml")))
    assert demand_report(merge, cfg, 3.0) == [] and len(demand_report(merge, cfg, 5.0)) == 1
    for case in "ABCD":  # the paper's sectors at its traffic: nothing over capacity
        assert demand_report(SectorSet(resolve_case(case)), cfg, 1.0) == []
    wide = SectorSet(resolve_case(write_sector(tmp_path, [[[0, 0], [0, 2]], [[0.6, 1.5], [-0.6, 0.49]]], "x.yaml")))
    (line,) = demand_report(wide, cfg, 3.0)  # a 130 deg crossing passes ~60 aircraft/h, here 80
    assert "crossing R0 x R1 at 1" in line and "occupancy" in line
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = make_env(funnel_case, num_envs=1, aircraft=4, compile=False, traffic=3)
    assert env.capacity_report == lines and lines[0].endswith("(traffic 3x: 40.0 aircraft/h per route)")
    assert [str(w.message) for w in caught if issubclass(w.category, TrafficWarning)] == env.capacity_report
    assert capacity_lines(EnvConfig(case=funnel_case, traffic=[1, 3])) == lines  # the densest of a range
    assert capacity_lines(EnvConfig(traffic=7))[0].startswith("env.traffic: arrivals 24 s apart on a route")
    with warnings.catch_warnings(record=True) as caught:  # many lines: the first ones, then their count
        warnings.simplefilter("always")
        env = make_env("generated:0-15", num_envs=1, aircraft=4, compile=False, traffic=3)
    shown = [str(w.message) for w in caught if issubclass(w.category, TrafficWarning)]
    assert len(env.capacity_report) > 5 and shown[:4] == env.capacity_report[:4] and len(shown) == 5
    assert f"{len(env.capacity_report) - 4} more shared stretches or crossings" in shown[-1]


def test_the_sync_free_path_reads_nothing_on_the_host_and_plays_the_same_steps(diverge_case):
    """A diverge and a shared stretch on the GPU path: no host read in steps and restarts, and the compacted
    path's observations until the first episode ends (then each path draws its restarts its own way)."""
    from torchrl.envs.utils import step_mdp

    from tests.test_device import HostReads

    def play(sync_free, steps):
        env = make_env(diverge_case, num_envs=4, aircraft=4, seed=3, compile=False, sync_free=sync_free, **SHORT)
        td, out, ended = env.reset(), [], []
        with HostReads() as reads:
            for _ in range(steps):
                full = env.step(td.update(hold(env)))
                out.append(full["next"].select(("agents", "observation"), ("agents", "intruders")).clone())
                ended.append(full["next", "done"].any())
                td = env.maybe_reset(step_mdp(full, reward_keys=env.reward_keys, done_keys=env.done_keys,
                                              action_keys=env.action_keys))
        return torch.stack(out), torch.stack(ended), reads.where

    free, ended, reads = play(True, 80)
    assert ended.any() and not reads, dict(reads)
    first = int(ended.nonzero()[0])
    assert (free[: first + 1] == play(False, first + 1)[0]).all()
