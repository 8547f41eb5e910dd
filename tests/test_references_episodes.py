"""Checks against independent references: numpy, plain python loops or numbers worked by hand, never the
code's own formula typed again. This file: episode bookkeeping (EpisodeTracker's order, convergence and rolling
scores, per sector too) and evaluation statistics (summarize). Tiny: no training run, no torch.compile."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from atc_torchrl.envs import STAT_KEYS
from atc_torchrl.evaluation.rollout import summarize
from atc_torchrl.training.episodes import EpisodeTracker


# ==== 4. episode bookkeeping =================================================================================
def _done_batch(done: np.ndarray, scores: dict[tuple[int, int], int]) -> TensorDict:
    """A [E, T] batch with ("next", "done") and ("next", "stats", *): the episode that ends at (e, t) has that
    score, and every other stat j is score * 10 + j, so that the order can be checked on every key."""
    e, t = done.shape
    stats = {k: torch.full((e, t), -1, dtype=torch.long) for k in STAT_KEYS}
    for (ei, ti), s in scores.items():
        for j, k in enumerate(STAT_KEYS):
            stats[k][ei, ti] = s * 10 + j if j else s
    return TensorDict(next=TensorDict(done=torch.as_tensor(done)[..., None], stats=TensorDict(stats, batch_size=[e, t]),
                                      batch_size=[e, t]), batch_size=[e, t])


def test_episode_tracker_orders_by_end_step_then_env():
    done = np.zeros((3, 4), bool)
    ends = {(2, 0): 1, (0, 1): 2, (1, 1): 3, (2, 1): 4, (0, 3): 5, (1, 3): 6}  # (env, step) -> score
    for (e, t) in ends:
        done[e, t] = True
    tracker = EpisodeTracker(aircraft=10, window=3)
    assert tracker.add(_done_batch(done, ends)) == 6
    # by step: step 0 env 2; step 1 envs 0, 1, 2; step 3 envs 0, 1
    assert tracker.stats["score"] == [1, 2, 3, 4, 5, 6]
    for j, k in enumerate(STAT_KEYS[1:], start=1):
        assert tracker.stats[k] == [s * 10 + j for s in range(1, 7)], k


def _brute_convergence(scores, aircraft, window):
    for end in range(1, len(scores) + 1):
        if end >= window and all(s == aircraft for s in scores[end - window:end]):
            return end
    return None


def _feed(tracker, seq, shapes, rng):
    """Feed the episode sequence `seq` in batches of the given [E, T] shapes, in the tracker's order."""
    pos = 0
    for e, t, count in shapes:
        cells = rng.choice(e * t, size=count, replace=False)
        cells = sorted(((c % t), (c // t)) for c in cells)  # (step, env): the order episodes end in
        done = np.zeros((e, t), bool)
        ends = {}
        for (ti, ei) in cells:
            done[ei, ti] = True
            ends[(ei, ti)] = seq[pos]
            pos += 1
        tracker.add(_done_batch(done, ends))
    assert pos == len(seq)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_episode_tracker_convergence_across_two_adds_matches_brute_force(seed):
    aircraft, window = 4, 5
    rng = np.random.default_rng(seed)
    seq = [int(x) for x in rng.integers(0, aircraft, size=40)]  # never optimal...
    for i in rng.choice(40, size=8, replace=False):  # ...except some stray optimal episodes
        seq[int(i)] = aircraft
    # the planted converged stretch: episodes 18..22 (0-based 17..21), straddling the two batches (20 | 20)
    for i in range(17, 22):
        seq[i] = aircraft
    seq[16] = 0  # so the stretch cannot start earlier
    expected = _brute_convergence(seq, aircraft, window)
    assert expected is not None and expected <= 22
    tracker = EpisodeTracker(aircraft=aircraft, window=window)
    _feed(tracker, seq, [(5, 6, 20), (4, 7, 20)], rng)
    assert tracker.stats["score"] == seq
    assert tracker.converged_at == expected


def test_episode_tracker_convergence_index_is_one_based_and_crosses_adds():
    """Convergence when the window completes inside the second add, for every split point."""
    aircraft, window = 3, 4
    rng = np.random.default_rng(7)
    for split in range(1, 12):
        seq = [int(x) for x in rng.integers(0, aircraft, size=16)]
        for i in range(5, 9):
            seq[i] = aircraft  # converged at episode 9 (1-based)
        want = _brute_convergence(seq, aircraft, window)
        tracker = EpisodeTracker(aircraft=aircraft, window=window)
        for part in (seq[:split], seq[split:]):
            done = np.zeros((len(part), 1), bool)
            done[:, 0] = True  # one step, envs in order
            ends = {(i, 0): s for i, s in enumerate(part)}
            tracker.add(_done_batch(done, ends))
        assert tracker.stats["score"] == seq
        assert tracker.converged_at == want, (split, seq)


@pytest.mark.parametrize("seed", [0, 1])
def test_episode_tracker_convergence_random_batches(seed):
    aircraft, window = 2, 3
    rng = np.random.default_rng(100 + seed)
    seq = [int(x) for x in rng.integers(0, aircraft + 1, size=30)]  # optimal = aircraft, often
    seq[:3] = [0, 0, 0]
    want = _brute_convergence(seq, aircraft, window)
    tracker = EpisodeTracker(aircraft=aircraft, window=window)
    _feed(tracker, seq, [(3, 4, 7), (2, 5, 9), (4, 4, 14)], rng)
    assert tracker.stats["score"] == seq
    assert tracker.converged_at == want
    np.testing.assert_allclose(tracker.rolling(), np.mean(seq[-window:]))
    steps = [s * 10 + STAT_KEYS.index("steps") for s in seq[-window:]]
    np.testing.assert_allclose(tracker.rolling("steps"), np.mean(steps))


def test_episode_tracker_rolling_matches_numpy():
    rng = np.random.default_rng(11)
    tracker = EpisodeTracker(aircraft=30, window=150)
    assert np.isnan(tracker.rolling())
    seq = [int(x) for x in rng.integers(0, 31, size=40)]
    done = np.ones((40, 1), bool)
    tracker.add(_done_batch(done, {(i, 0): s for i, s in enumerate(seq)}))
    np.testing.assert_allclose(tracker.rolling(), np.mean(seq))  # fewer than window: all
    more = [int(x) for x in rng.integers(0, 31, size=200)]
    done = np.ones((200, 1), bool)
    tracker.add(_done_batch(done, {(i, 0): s for i, s in enumerate(more)}))
    allseq = np.array(seq + more)
    np.testing.assert_allclose(tracker.rolling(), np.mean(allseq[-150:]))
    assert tracker.episodes == 240


# ==== 5. evaluation statistics ===============================================================================
@pytest.mark.parametrize("scores", [[30, 28, 29, 25, 30], [30, 28, 29, 25], [27, 30], [26, 30, 30, 29, 27, 28]])
def test_summarize_matches_numpy(scores):
    result = {"score": scores, "actions": [3, 10, 7], "los_aircraft": [1] * len(scores), "los_pairs": [2] * len(scores)}
    s = summarize(result)
    a = np.array(scores, dtype=np.float64)
    assert s["episodes"] == len(scores)
    assert s["score_mean"] == pytest.approx(np.mean(a), abs=5e-5)
    assert s["score_std"] == pytest.approx(np.std(a, ddof=1), abs=5e-5)  # the sample std (ddof = 1)
    assert s["score_median"] == pytest.approx(np.median(a), abs=1e-12)  # even counts: mean of the middle two
    assert s["action_fraction"] == pytest.approx({"decelerate": 0.15, "hold": 0.5, "accelerate": 0.35})
    assert s["los_aircraft_per_episode"] == 1.0 and s["los_pairs_per_episode"] == 2.0
    json.dumps(s)  # JSON-friendly
    assert isinstance(s["score_median"], float)


def test_summarize_worked_numbers():
    s = summarize({"score": [30, 28, 29, 25], "actions": [0, 1, 0], "los_aircraft": [0] * 4, "los_pairs": [0] * 4})
    assert s["score_mean"] == 28.0  # 112 / 4
    assert s["score_median"] == 28.5  # (28 + 29) / 2, not the lower middle 28
    assert s["score_std"] == pytest.approx(2.1602, abs=1e-4)  # sqrt(14 / 3)


def test_episode_tracker_per_sector_rolling_and_checkpoints_from_before_the_sector_stat():
    """rolling_by_sector: each sector's mean over its own last `window` episodes; a tracker saved before the
    sector statistic existed loads with sector -1 (unknown) for its episodes."""
    rng = np.random.default_rng(5)
    scores, sectors = rng.integers(20, 31, size=60).tolist(), rng.integers(0, 3, size=60).tolist()
    tracker = EpisodeTracker(aircraft=30, window=7)
    done = np.ones((60, 1), bool)
    batch = _done_batch(done, {(i, 0): s for i, s in enumerate(scores)})
    batch["next", "stats", "sector"] = torch.tensor(sectors)[:, None]
    tracker.add(batch)
    for i, got in enumerate(tracker.rolling_by_sector(4)):
        mine = [s for s, sec in zip(scores, sectors) if sec == i][-7:]
        assert (np.isnan(got) and not mine) or got == pytest.approx(np.mean(mine))
    assert np.isnan(tracker.rolling_by_sector(4)[3])
    old = tracker.state_dict()
    del old["stats"]["sector"]
    again = EpisodeTracker(aircraft=30, window=7)
    again.load_state_dict(old)
    assert again.stats["sector"] == [-1] * 60 and again.stats["score"] == scores
