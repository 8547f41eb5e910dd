"""Checks against independent references: numpy, plain python loops or numbers worked by hand, never the
code's own formula typed again. GAE per aircraft slot, advantage normalisation over valid entries, the PPO
loss under garbage in masked entries, episode bookkeeping, evaluation statistics, the reward and the seed
streams. Everything here is tiny (no training run, no torch.compile)."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from atc_torchrl import make_env
from atc_torchrl.config import AlgoConfig
from atc_torchrl.envs import STAT_KEYS
from atc_torchrl.envs.separation import separation_reward
from atc_torchrl.evaluation.rollout import ConstantPolicy, summarize
from atc_torchrl.models import make_actor_critic
from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD
from atc_torchrl.training.episodes import EpisodeTracker
from atc_torchrl.training.ppo import add_advantages, make_loss, valid_entries

OBS = ("agents", "observation")
VALUE, ADV, TARGET = ("agents", "state_value"), ("agents", "advantage"), ("agents", "value_target")
GARBAGE = 1.0e4  # large, finite: a leak shows, and 0 * garbage stays 0


# ==== 1. GAE per aircraft slot ===============================================================================
# The value network of these tests: V(s) = 1.5 * obs[0] - 0.5 * obs[1] + 0.25 (any known function will do).
def f_value_np(obs: np.ndarray) -> np.ndarray:
    return 1.5 * obs[..., 0] - 0.5 * obs[..., 1] + 0.25


def _value_fn(obs):
    return (1.5 * obs[..., 0] - 0.5 * obs[..., 1] + 0.25).unsqueeze(-1)


BODY = TensorDictModule(_value_fn, in_keys=[OBS], out_keys=[VALUE])


def make_batch(obs, next_obs, value, reward, done, term, mask, next_mask, truncated, k=2):
    """A collected batch [E, T] (M slots) from numpy arrays: obs/next_obs [E,T,M,5], value/reward [E,T,M],
    done/term/mask/next_mask [E,T,M] bool, truncated [E,T] bool."""
    e, t, m = mask.shape
    f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
    b = lambda a: torch.as_tensor(np.asarray(a, dtype=bool))  # noqa: E731

    def agents(o, msk, **extra):
        return TensorDict(observation=f32(o), intruders=torch.zeros(e, t, m, k, 7),
                          intruder_mask=torch.zeros(e, t, m, k, dtype=torch.bool), mask=b(msk), **extra,
                          batch_size=[e, t, m])

    nxt = TensorDict(
        agents=agents(next_obs, next_mask, reward=f32(reward)[..., None], done=b(done)[..., None],
                      terminated=b(term)[..., None]),
        truncated=b(truncated)[..., None], done=b(done).all(-1, keepdims=True), batch_size=[e, t],
    )
    root = agents(obs, mask, state_value=f32(value)[..., None])
    return TensorDict(agents=root, next=nxt, batch_size=[e, t])


def gae_reference(next_obs, value, reward, done, term, gamma, lmbda):
    """Plain backward recursion per (episode, slot): V(s_{t+1}) is the value of the state the step led to."""
    e_n, t_n, m_n = reward.shape
    adv = np.zeros((e_n, t_n, m_n))
    v_next = f_value_np(next_obs)
    for e in range(e_n):
        for m in range(m_n):
            a_next = 0.0
            for t in reversed(range(t_n)):
                delta = reward[e, t, m] + gamma * v_next[e, t, m] * (1.0 - term[e, t, m]) - value[e, t, m]
                a_next = delta + gamma * lmbda * (1.0 - done[e, t, m]) * a_next
                adv[e, t, m] = a_next
    return adv, adv + value


def scenario(seed=0):
    """E = 3 episodes, T = 6 steps, M = 3 slots; every episode of the batch as a real collector would see it.

    env 0: one episode through the whole batch. Slot 0 active throughout (bootstraps across the cut); slot 1
           leaves during step 2 (terminated from then on); slot 2 enters at step 3 (inactive before).
    env 1: the episode ends at step 2 (every slot done and terminated), a new one starts at step 3: slot 0
           active from 3, slot 1 enters at 4, slot 2 never enters.
    env 2: the episode is truncated at step 3 (every slot done, none terminated: bootstrap from its own final
           state), a new one starts at step 4 with slots 0 and 1.
    Inactive entries hold garbage values and rewards.
    """
    rng = np.random.default_rng(seed)
    E, T, M = 3, 6, 3
    # states s_0 .. s_T per (env, slot); a reset replaces the next root state by a new episode's first state
    states = rng.normal(size=(E, T + 1, M, 5))
    obs = states[:, :-1].copy()
    next_obs = states[:, 1:].copy()
    active = np.zeros((E, T, M), dtype=bool)  # the mask of s_t (the decision step)
    done = np.zeros((E, T, M), dtype=bool)
    term = np.zeros((E, T, M), dtype=bool)
    truncated = np.zeros((E, T), dtype=bool)
    # env 0
    active[0, :, 0] = True
    active[0, :3, 1] = True
    done[0, 2:, 1] = term[0, 2:, 1] = True
    active[0, 3:, 2] = True
    # env 1: episode 1 ends at step 2; episode 2 from step 3
    active[1, :3, :] = True
    done[1, 2, :] = term[1, 2, :] = True
    active[1, 3:, 0] = True
    active[1, 4:, 1] = True
    obs[1, 3] = rng.normal(size=(M, 5)) + 3.0  # the new episode's first state is not the old one's last
    # env 2: truncated at step 3; new episode from step 4
    active[2, :4, :2] = True
    done[2, 3, :] = True
    truncated[2, 3] = True
    active[2, 4:, :2] = True
    obs[2, 4] = rng.normal(size=(M, 5)) - 3.0
    next_mask = np.concatenate([active[:, 1:], active[:, -1:]], axis=1)
    value = np.where(active, f_value_np(obs), GARBAGE)  # what the policy wrote while collecting
    reward = np.where(active, rng.normal(size=(E, T, M)) * 0.1 - 0.05, GARBAGE)
    return dict(obs=obs, next_obs=next_obs, value=value, reward=reward, done=done, term=term, mask=active,
                next_mask=next_mask, truncated=truncated)


def _gae(sc, gamma=0.9, lmbda=0.8):
    batch = add_advantages(make_batch(**sc), BODY, gamma, lmbda)
    ref_adv, ref_target = gae_reference(sc["next_obs"], sc["value"], sc["reward"], sc["done"], sc["term"], gamma, lmbda)
    adv = batch.get(ADV).squeeze(-1).double().numpy()
    target = batch.get(TARGET).squeeze(-1).double().numpy()
    return adv, target, ref_adv, ref_target, sc["mask"]


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_gae_hand_worked_numbers():
    """One slot, 2 steps, gamma = lambda = 0.5, V(s0)=1, V(s1)=2, V(s2)=4 (bootstrap across the cut), r=1, 1:
    delta1 = 1 + 0.5*4 - 2 = 1, delta0 = 1 + 0.5*2 - 1 = 1, A1 = 1, A0 = 1 + 0.25*1 = 1.25; targets 3, 2.25.
    The aircraft leaving during step 1 instead: delta1 = 1 - 2 = -1, A0 = 1 + 0.25*(-1) = 0.75; targets 1, 1.75."""
    def obs_with_value(v):  # V = 1.5 * x0 + 0.25 with x1 = 0
        o = np.zeros(5)
        o[0] = (v - 0.25) / 1.5
        return o

    obs = np.stack([obs_with_value(1.0), obs_with_value(2.0)])[None, :, None]  # [1, 2, 1, 5]
    next_obs = np.stack([obs_with_value(2.0), obs_with_value(4.0)])[None, :, None]
    base = dict(obs=obs, next_obs=next_obs, value=np.array([[[1.0], [2.0]]]), reward=np.ones((1, 2, 1)),
                mask=np.ones((1, 2, 1), bool), next_mask=np.ones((1, 2, 1), bool), truncated=np.zeros((1, 2), bool))
    nodone = np.zeros((1, 2, 1), bool)
    out = add_advantages(make_batch(**base, done=nodone, term=nodone), BODY, 0.5, 0.5)
    _close(out.get(ADV).flatten().numpy(), [1.25, 1.0])
    _close(out.get(TARGET).flatten().numpy(), [2.25, 3.0])
    left = np.array([[[False], [True]]])
    out = add_advantages(make_batch(**base, done=left, term=left), BODY, 0.5, 0.5)
    _close(out.get(ADV).flatten().numpy(), [0.75, -1.0])
    _close(out.get(TARGET).flatten().numpy(), [1.75, 1.0])


def test_gae_slot_that_leaves_is_not_bootstrapped():
    adv, target, ref_adv, ref_target, mask = _gae(scenario())
    sel = mask[0, :, 1]  # env 0, slot 1: active at steps 0..2, leaves during step 2
    assert sel.tolist() == [True, True, True, False, False, False]
    _close(adv[0, sel, 1], ref_adv[0, sel, 1])
    _close(target[0, sel, 1], ref_target[0, sel, 1])
    # at the leaving step A = r - V exactly (nothing after it)
    sc = scenario()
    _close(adv[0, 2, 1], sc["reward"][0, 2, 1] - sc["value"][0, 2, 1])


def test_gae_slot_that_enters_mid_batch_sees_no_inactive_entries():
    sc = scenario()
    adv, target, ref_adv, ref_target, mask = _gae(sc)
    sel = mask[0, :, 2]  # env 0, slot 2: enters at step 3
    assert sel.tolist() == [False, False, False, True, True, True]
    _close(adv[0, sel, 2], ref_adv[0, sel, 2])
    _close(target[0, sel, 2], ref_target[0, sel, 2])
    # other garbage in every inactive entry (values, rewards, flags' observations) changes no active entry
    sc2 = {k: v.copy() for k, v in sc.items()}
    inactive = ~sc["mask"]
    sc2["value"][inactive] = -3.0 * GARBAGE
    sc2["reward"][inactive] = 7.0 * GARBAGE
    sc2["obs"][inactive] = 11.0
    adv2, target2, *_ = _gae(sc2)
    _close(adv2[mask], adv[mask])
    _close(target2[mask], target[mask])


def test_gae_episode_reset_inside_the_batch():
    adv, target, ref_adv, ref_target, mask = _gae(scenario())
    _close(adv[1][mask[1]], ref_adv[1][mask[1]])
    _close(target[1][mask[1]], ref_target[1][mask[1]])
    sc = scenario()
    # the end step: A = r - V for every slot (the new episode's values at step 3 are not bootstrapped)
    _close(adv[1, 2], sc["reward"][1, 2] - sc["value"][1, 2])


def test_gae_truncated_episode_bootstraps_from_its_own_final_state():
    adv, target, ref_adv, ref_target, mask = _gae(scenario())
    _close(adv[2][mask[2]], ref_adv[2][mask[2]])
    _close(target[2][mask[2]], ref_target[2][mask[2]])
    sc = scenario()
    own = f_value_np(sc["next_obs"][2, 3, :2])  # V of the truncated episode's last state
    _close(adv[2, 3, :2], sc["reward"][2, 3, :2] + 0.9 * own - sc["value"][2, 3, :2])


def test_gae_bootstraps_across_the_batch_cut():
    adv, target, ref_adv, ref_target, mask = _gae(scenario())
    sc = scenario()
    last = f_value_np(sc["next_obs"][:, -1])  # body(next observation at T-1)
    for e, m in [(0, 0), (0, 2), (1, 0), (1, 1), (2, 0), (2, 1)]:
        assert mask[e, -1, m]
        _close(adv[e, -1, m], sc["reward"][e, -1, m] + 0.9 * last[e, m] - sc["value"][e, -1, m])
    _close(adv[mask], ref_adv[mask])
    _close(target[mask], ref_target[mask])


# ==== 2. advantage normalisation over the valid entries ======================================================
def _train_batch(e, t, m, k, rng, mask):
    n = (e, t, m)
    return TensorDict(
        agents=TensorDict(
            observation=torch.randn(*n, 5, generator=rng), intruders=torch.randn(*n, k, 7, generator=rng),
            intruder_mask=torch.rand(*n, k, generator=rng) < 0.5, mask=mask,
            action=torch.randint(0, 3, n, generator=rng), action_log_prob=-torch.rand(n, generator=rng),
            advantage=torch.randn(*n, 1, generator=rng) * 2 + 0.7, value_target=torch.randn(*n, 1, generator=rng),
            batch_size=list(n),
        ),
        batch_size=[e, t],
    )


def test_valid_entries_normalise_over_masked_entries_only():
    """Mean 0 and std 1 over exactly the valid entries, with the unbiased std (numpy ddof=1, torch's
    default); garbage in the masked entries changes nothing."""
    rng = torch.Generator().manual_seed(3)
    mask = torch.rand(2, 4, 3, generator=rng) < 0.4
    mask[0, 0, 0] = mask[1, 3, 2] = True
    mask[0, 0, 1] = False
    batch = _train_batch(2, 4, 3, 2, rng, mask)
    raw = batch.get(ADV).squeeze(-1).numpy().astype(np.float64)
    valid = raw[mask.numpy()]  # row-major order, as boolean indexing of the batch
    assert 2 < valid.size < raw.size
    want = (valid - valid.mean()) / valid.std(ddof=1)
    flat = valid_entries(batch.clone())
    assert flat.batch_size == torch.Size([valid.size])
    got = flat.get("advantage").squeeze(-1).double().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # not the biased std
    assert not np.allclose(got, (valid - valid.mean()) / valid.std(ddof=0), rtol=1e-3, atol=1e-4)
    # garbage in the masked entries: the same result
    bad = batch.clone()
    adv = bad.get(ADV)
    adv[~mask] = GARBAGE
    bad.set(ADV, adv)
    got2 = valid_entries(bad).get("advantage").squeeze(-1).double().numpy()
    np.testing.assert_allclose(got2, want, rtol=1e-5, atol=1e-6)


# ==== 3. the PPO loss and its gradients ignore masked slots and padded intruders =============================
def _loss_and_grads(loss, params, td):
    out = loss(td.clone())
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    for p in params:
        p.grad = None
    total.backward()
    vals = {k: out[k].detach().clone() for k in ("loss_objective", "loss_critic", "loss_entropy")}
    return vals, [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in params]


def test_ppo_loss_and_gradients_ignore_garbage_in_masked_entries():
    torch.manual_seed(0)
    actor, critic = make_actor_critic("d2mav_a", enc_dim=8, hidden_dim=16)
    loss = make_loss(actor, critic, AlgoConfig())
    params = [p for p in loss.parameters() if p.requires_grad]
    rng = torch.Generator().manual_seed(5)
    n, k = 12, 4
    mask = torch.tensor([True, False] * 6)
    imask = torch.rand(n, k, generator=rng) < 0.5
    imask[0] = False  # an aircraft without intruders
    imask[2] = True  # and one with all slots real
    agents = TensorDict(
        observation=torch.randn(n, 5, generator=rng), intruders=torch.randn(n, k, 7, generator=rng) * imask[..., None],
        intruder_mask=imask, mask=mask, action=torch.randint(0, 3, (n,), generator=rng),
        action_log_prob=torch.full((n,), -1.1) + 0.1 * torch.randn(n, generator=rng),
        advantage=torch.randn(n, 1, generator=rng), value_target=torch.randn(n, 1, generator=rng),
        batch_size=[n],
    )
    td = TensorDict(agents=agents, batch_size=[n])
    ref_vals, ref_grads = _loss_and_grads(loss, params, td)
    assert all(torch.isfinite(v).all() for v in ref_vals.values())
    assert any(g.abs().sum() > 0 for g in ref_grads)

    bad = td.clone()
    a = bad.get("agents")
    rows = ~mask
    a.get("observation")[rows] = GARBAGE
    a.get("intruders")[rows] = -GARBAGE
    a.get("intruder_mask")[rows] = True  # a masked row's "intruders" look real: still nothing may change
    a.get("intruders")[~imask & mask.unsqueeze(-1)] = GARBAGE  # padding of the valid rows
    a.get("action")[rows] = (a.get("action")[rows] + 1) % 3
    a.get("action_log_prob")[rows] = -GARBAGE
    a.get("advantage")[rows] = GARBAGE
    a.get("value_target")[rows] = -GARBAGE
    vals, grads = _loss_and_grads(loss, params, bad)
    for key in ref_vals:
        torch.testing.assert_close(vals[key], ref_vals[key], rtol=1e-6, atol=1e-7, msg=key)
    for (name, _), g, g0 in zip(loss.named_parameters(), grads, ref_grads):
        torch.testing.assert_close(g, g0, rtol=1e-5, atol=1e-7, msg=name)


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
