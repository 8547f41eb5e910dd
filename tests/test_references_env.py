"""Checks against independent references: numpy, plain python loops or numbers worked by hand, never the
code's own formula typed again. This file: the reward (worked numbers, and an env step with the speed-change
penalty) and the seed streams of training workers and evaluation shards. Tiny: no torch.compile."""

from __future__ import annotations

import signal

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from atc_torchrl import make_env
from atc_torchrl.envs.separation import separation_reward
from atc_torchrl.evaluation.rollout import ConstantPolicy
from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD


# ==== 6. the reward ==========================================================================================
# alpha 0.1, delta 0.05, psi 0.001, radius 10 nm, LOS 3 nm (docs/reference/case_studies.md):
# R(s) = -1 (d < 3), -0.1 + 0.05 * d / 10 (3 <= d < 10), 0 (d >= 10).
REWARD_TABLE = [
    (0.0, -1.0), (2.999, -1.0),
    (3.0, -0.085),  # -0.1 + 0.015
    (5.0, -0.075),  # -0.1 + 0.025
    (7.5, -0.0625),  # -0.1 + 0.0375
    (9.99, -0.05005),  # -0.1 + 0.04995
    (10.0, 0.0), (25.0, 0.0), (1.0e9, 0.0),
]


def test_separation_reward_worked_numbers():
    d = torch.tensor([x for x, _ in REWARD_TABLE], dtype=torch.float64)
    got = separation_reward(d, 3.0, 0.1, 0.05, 10.0)
    np.testing.assert_allclose(got.numpy(), [r for _, r in REWARD_TABLE], rtol=0, atol=1e-9)
    got32 = separation_reward(d.float(), 3.0, 0.1, 0.05, 10.0)
    np.testing.assert_allclose(got32.double().numpy(), [r for _, r in REWARD_TABLE], rtol=0, atol=1e-6)


def _placed(route, s):
    """A case-A env whose aircraft fly the given routes [E, 2] at distances s [E, 2], all active at t = 0."""
    e = len(route)
    env = make_env(case="A", num_envs=e, aircraft=2, seed=0, compile=False)
    env.reset()
    st = env.state
    st["route"], st["s"] = torch.tensor(route), torch.tensor(s)
    st["v"] = torch.full((e, 2), env.dynamics.tas_init)
    st["acc"] = torch.zeros(e, 2)
    st["arrival"] = torch.zeros(e, 2, dtype=torch.long)
    st["entered"] = torch.ones(e, 2, dtype=torch.bool)
    for k in ("left", "los", "success"):
        st[k] = torch.zeros(e, 2, dtype=torch.bool)
    st["pos"] = env.sectors.locate(st["route"], st["s"])
    return env, st


def test_env_step_reward_with_speed_change_penalty():
    """Two aircraft placed by hand in each of 2 episodes on case A (straight routes):
    episode 0: one on each route's first point (about 35 nm apart: R(s) = 0); slot 0 decelerates, slot 1
               holds -> rewards -0.001, 0.
    episode 1: both on route 0, 5 nm apart; the trailing one (slot 0) decelerates, the leader holds at the
               same speed, so the gap only grows and the closest approach is 5 nm: R(s) = -0.1 + 0.05*0.5 =
               -0.075 each -> rewards -0.076, -0.075."""
    env, st = _placed([[0, 1], [0, 0]], [[0.0, 0.0], [20.0, 25.0]])
    gap = (st["pos"][1, 0] - st["pos"][1, 1]).norm()
    assert abs(float(gap) - 5.0) < 1e-4 and float((st["pos"][0, 0] - st["pos"][0, 1]).norm()) > 30.0
    td = TensorDict(agents=TensorDict(action=torch.tensor([[DECELERATE, HOLD], [DECELERATE, HOLD]]), batch_size=[2, 2]),
                    batch_size=[2])
    out = env.step(td)
    reward = out.get(("next", "agents", "reward")).squeeze(-1).double().numpy()
    np.testing.assert_allclose(reward, [[-0.001, 0.0], [-0.076, -0.075]], rtol=0, atol=1e-6)
    assert int(env.state["speed_changes"][0]) == 1 and int(env.state["speed_changes"][1]) == 1
    # accelerating is a speed change too; holding twice is not
    env2, st = _placed([[0, 1]], [[0.0, 0.0]])
    td = TensorDict(agents=TensorDict(action=torch.tensor([[ACCELERATE, HOLD]]), batch_size=[1, 2]), batch_size=[1])
    reward = env2.step(td).get(("next", "agents", "reward")).squeeze(-1).double().numpy()
    np.testing.assert_allclose(reward, [[-0.001, 0.0]], rtol=0, atol=1e-6)


# ==== 7. seed streams ========================================================================================
CASE_A = {"case": "A", "aircraft": 30, "compile": False}


def _traffic(env):
    env.reset()
    return env.state["arrival"].clone(), env.state["route"].clone()


def _same(a, b):
    return torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.fixture
def no_side_effects(monkeypatch):
    """EnvMaker(worker=w) ignores SIGINT and reseeds torch; _play_shard(shard > 0) sets torch's threads:
    keep the test process as it was."""
    monkeypatch.setattr(signal, "signal", lambda *a, **k: None)
    threads = torch.get_num_threads()
    with torch.random.fork_rng():
        yield
    torch.set_num_threads(threads)


def _train_traffic(seed, worker):
    from atc_torchrl.training.collect import EnvMaker

    return _traffic(EnvMaker(CASE_A, 2, seed, worker=worker)())


def _eval_traffic(seed, shard, monkeypatch):
    import atc_torchrl.evaluation.rollout as rollout
    from atc_torchrl.evaluation.evaluate import _play_shard

    def fake_play(env, policy, episodes, **kw):  # the env the shard built, instead of playing it
        return {"traffic": _traffic(env)}

    monkeypatch.setattr(rollout, "play", fake_play)
    result, env_seed = _play_shard(ConstantPolicy(), CASE_A, 2, 2, seed, shard, "cpu", False)
    return result["traffic"], env_seed


def test_seed_streams_draw_different_traffic(no_side_effects, monkeypatch):
    train0, train1 = _train_traffic(0, 0), _train_traffic(0, 1)
    assert _same(_train_traffic(0, None), train0)  # in-process collection is worker 0's stream
    (ev0, s0), (ev1, s1), (ev2, s2) = (_eval_traffic(0, k, monkeypatch) for k in (0, 1, 2))
    assert len({s0, s1, s2}) == 3
    streams = {"train/0": train0, "train/1": train1, "eval": ev0, "eval/1": ev1, "eval/2": ev2}
    names = list(streams)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not _same(streams[a], streams[b]), (a, b)
    # the same seed: identical traffic
    assert _same(_train_traffic(0, 1), train1)
    assert _same(_eval_traffic(0, 2, monkeypatch)[0], ev2)
    # seed 0's worker 1 is not seed 1's worker 0 (nor seed 1's evaluation shard 0 seed 0's shard 1)
    assert not _same(train1, _train_traffic(1, 0))
    assert not _same(ev1, _eval_traffic(1, 0, monkeypatch)[0])
