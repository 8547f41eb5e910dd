"""Checks against independent references: numpy, plain python loops or numbers worked by hand, never the
code's own formula typed again. This file: the PPO update's pieces, GAE per aircraft slot, advantage
normalisation over valid entries, and the PPO loss under garbage in masked entries. Episode bookkeeping and
evaluation statistics: tests/test_references_episodes.py; the reward and seed streams:
tests/test_references_env.py. Everything here is tiny (no training run, no torch.compile)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from atc_torchrl.config import AlgoConfig
from atc_torchrl.models import make_actor_critic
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
