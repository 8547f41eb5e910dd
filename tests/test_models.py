"""Policy networks: shapes, exact masking, sorting of the baselines, and the torchrl actor/critic with
ClipPPOLoss (the shared trunk runs once per loss forward; masked slots contribute nothing)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from atc_torchrl.envs.features import INT_DIST, INT_INT_D_X, INT_OWN_D_X, INT_SPEED, OWN_SPEED
from atc_torchrl.models import (NETWORKS, D2MANet, D2MAVANet, D2MAVNet, RandomPolicy, make_actor_critic, make_net,
                                relevance_key, sort_intruders)
from atc_torchrl.models.policy import (ACTION_KEY, INTRUDER_MASK_KEY, INTRUDERS_KEY, LOG_PROB_KEY, LOGITS_KEY,
                                       MASK_KEY, OBS_KEY, VALUE_KEY)

torch.set_num_threads(1)
SMALL = dict(enc_dim=16, hidden_dim=32)  # the paper's widths are defaults; small ones keep the tests fast


def _inputs(lead=(2, 3), k=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(*lead, 5, generator=g)
    intr = torch.rand(*lead, k, 7, generator=g)
    mask = torch.rand(*lead, k, generator=g) > 0.4
    if k:
        mask.view(-1, k)[0] = False  # at least one aircraft without intruders
        mask.view(-1, k)[1] = True  # and one with a full list
    intr = intr * mask.unsqueeze(-1)  # the env's padding is zeros
    return obs, intr, mask


@pytest.mark.parametrize("name", sorted(NETWORKS))
@pytest.mark.parametrize("lead,k", [((4,), 3), ((2, 3, 4), 6), ((2, 4), 0)])
def test_shapes(name, lead, k):
    logits, value = make_net(name, **SMALL)(*_inputs(lead, k))
    assert logits.shape == (*lead, 3) and value.shape == (*lead, 1)
    assert torch.isfinite(logits).all() and torch.isfinite(value).all()


def test_paper_widths():
    net = D2MAVANet()
    assert net.own_encoder[0].weight.shape == (128, 5) and net.int_encoder[0].weight.shape == (128, 7)
    assert net.W1.weight.shape == (128, 128) and net.W1.bias is None and net.W2.bias is None
    assert [m.out_features for m in net.trunk if hasattr(m, "out_features")] == [256, 256]
    assert net.head.out_features == 4 and net.trunk[1].negative_slope == 0.2
    assert (net.head.bias == 0).all()  # Keras init: zero biases


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_padding_changes_nothing(name):
    net = make_net(name, **SMALL)
    obs, intr, mask = _inputs((3, 4), k=5)
    ref = net(obs, intr, mask)
    # Insert padded entries between and after the real ones, holding garbage (even inf / nan).
    garbage = torch.randn(3, 4, 4, 7) * 100
    garbage[0, 0, 0, 0], garbage[1, 1, 1, 1] = float("inf"), float("nan")
    big_i = torch.cat([garbage[..., :2, :], intr[..., :3, :], garbage[..., 2:, :], intr[..., 3:, :]], dim=-2)
    no = torch.zeros(3, 4, 2, dtype=torch.bool)
    big_m = torch.cat([no, mask[..., :3], no, mask[..., 3:]], dim=-1)
    out = net(obs, big_i, big_m)
    for a, b in zip(ref, out):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_intruder_order_changes_nothing(name):
    # D2MAV-A by construction; the baselines because they sort the intruders themselves.
    net = make_net(name, **SMALL)
    obs, intr, mask = _inputs((3, 4), k=6)
    perm = torch.randperm(6, generator=torch.Generator().manual_seed(1))
    for a, b in zip(net(obs, intr, mask), net(obs, intr[..., perm, :], mask[..., perm])):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_no_intruders_is_finite_forward_and_backward(name):
    net = make_net(name, **SMALL)
    obs, intr, mask = _inputs((2, 3), k=4)
    mask[0] = False
    logits, value = net(obs, intr, mask)
    (logits.sum() + value.sum()).backward()
    assert torch.isfinite(logits).all() and torch.isfinite(value).all()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_attention_without_intruders_is_zero_and_ignores_padding():
    net = D2MAVANet(**SMALL)
    s = net.own_encoder(torch.rand(2, 5))
    mask = torch.tensor([[False, False, False], [True, False, True]])
    intr = torch.rand(2, 3, 7) * mask.unsqueeze(-1)
    eta, c = net.attention(s, intr, mask)
    assert (eta[0] == 0).all() and (c[0] == 0).all() and (net.summarize(s, None, intr, mask)[0] == 0).all()
    assert eta[1, 1] == 0 and torch.isclose(eta[1].sum(), torch.tensor(1.0))


def test_lstm_processes_the_closest_last():
    mask = torch.tensor([[True, True, True, False]])
    dist = torch.tensor([[0.3, 0.1, 0.5, 0.0]])
    assert sort_intruders(dist, mask, closest_last=True).tolist() == [[2, 0, 1, 3]]  # far ... close, pad
    assert sort_intruders(dist, mask).tolist() == [[1, 0, 2, 3]]  # close ... far, pad
    # The network really feeds them in that order: compare with the LSTM run by hand on 2, 0, 1.
    net = D2MAVNet(**SMALL)
    intr = torch.rand(1, 4, 7) * mask.unsqueeze(-1)
    intr[..., INT_DIST] = dist
    own = torch.rand(1, 5)
    s = net.own_encoder(own)
    _, (h_n, _) = net.lstm(net.int_encoder(intr[:, [2, 0, 1]]))
    torch.testing.assert_close(net.summarize(s, own, intr, mask), h_n[-1])


def test_lstm_rows_of_different_lengths_match_one_by_one():
    # pack_padded_sequence(enforce_sorted=False) reorders rows by length; the summaries must come back
    # in the input's row order.
    net = D2MAVNet(**SMALL)
    obs, intr, mask = _inputs((6,), k=4, seed=5)
    s = net.own_encoder(obs)
    batch = net.summarize(s, obs, intr, mask)
    for i in range(6):
        torch.testing.assert_close(batch[i : i + 1], net.summarize(s[i : i + 1], obs[i : i + 1], intr[i : i + 1],
                                                                  mask[i : i + 1]))
    assert (batch[mask.sum(-1) == 0] == 0).all()


def _figure_example():
    """The paper's sorting figure: A is closest but crosses the intersection long before the ownship
    arrives; B is farther but arrives at about the same time; C is behind on the same route."""
    own = torch.zeros(1, 5)
    own[0, OWN_SPEED] = 0.5
    intr = torch.zeros(1, 3, 7)
    intr[0, :, INT_SPEED] = 0.5
    #             dist, own->X, int->X  (/100 nm)
    for i, (d, ox, ix) in enumerate([(0.15, 0.40, 0.05), (0.55, 0.40, 0.42), (0.10, -0.10, 0.0)]):
        intr[0, i, INT_DIST], intr[0, i, INT_OWN_D_X], intr[0, i, INT_INT_D_X] = d, ox, ix
    return own, intr, torch.ones(1, 3, dtype=torch.bool)


def test_time_sort_prefers_the_intruder_closer_in_time():
    own, intr, mask = _figure_example()
    assert sort_intruders(relevance_key(own, intr, "distance"), mask).tolist() == [[2, 0, 1]]
    assert sort_intruders(relevance_key(own, intr, "time"), mask).tolist() == [[1, 2, 0]]
    # D2MA-Time with N = 1 keeps B, D2MA keeps C.
    for sort, kept in [("time", 1), ("distance", 2)]:
        net = D2MANet(n_closest=1, sort=sort, **SMALL)
        torch.testing.assert_close(net.summarize(None, own, intr, mask), net.int_encoder(intr[:, kept]))


def test_d2ma_zero_fills_missing_intruders():
    net = D2MANet(n_closest=3, **SMALL)
    own, intr, _ = _figure_example()
    mask = torch.tensor([[True, False, True]])
    summary = net.summarize(None, own, intr * mask.unsqueeze(-1), mask).view(1, 3, -1)
    torch.testing.assert_close(summary[:, 0], net.int_encoder(intr[:, 2]))  # C (0.10 nm) first
    torch.testing.assert_close(summary[:, 1], net.int_encoder(intr[:, 0]))
    assert (summary[:, 2] == 0).all()


def test_random_policy():
    td = TensorDict({"agents": TensorDict({"mask": torch.ones(4, 6, dtype=torch.bool)}, [4, 6])}, [4])
    a = RandomPolicy(seed=3)(td.clone())[ACTION_KEY]
    assert a.shape == (4, 6) and a.dtype == torch.int64 and set(a.unique().tolist()) <= {0, 1, 2}
    assert torch.equal(a, RandomPolicy(seed=3)(td.clone())[ACTION_KEY])
    assert set(RandomPolicy()(TensorDict({"agents": {"mask": torch.ones(3000, dtype=torch.bool)}}))[
        ACTION_KEY].unique().tolist()) == {0, 1, 2}


def _batch(actor, E=2, T=3, M=4, K=5, active=True):
    obs, intr, mask = _inputs((E, T, M), k=K)
    slot = torch.rand(E, T, M, generator=torch.Generator().manual_seed(2)) > 0.3 if active else \
        torch.zeros(E, T, M, dtype=torch.bool)
    intr_mask = mask & slot.unsqueeze(-1)
    agents = TensorDict({"observation": obs * slot.unsqueeze(-1), "intruders": intr * intr_mask.unsqueeze(-1),
                         "intruder_mask": intr_mask, "mask": slot}, [E, T, M])
    td = TensorDict({"agents": agents}, [E, T])
    with torch.no_grad():
        actor(td)  # as the collector would: action, log-prob and the (soon stale) value
    td["agents", "advantage"] = torch.randn(E, T, M, 1)
    td["agents", "value_target"] = torch.randn(E, T, M, 1)
    td["next"] = TensorDict({"agents": TensorDict({
        "reward": torch.randn(E, T, M, 1), "done": torch.zeros(E, T, M, 1, dtype=torch.bool),
        "terminated": torch.zeros(E, T, M, 1, dtype=torch.bool)}, [E, T, M])}, [E, T])
    return td


def _loss(actor, critic):
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-4, critic_coeff=1.0,
                       loss_critic_type="l2", normalize_advantage=False)
    loss.set_keys(advantage=("agents", "advantage"), value_target=("agents", "value_target"), value=VALUE_KEY,
                  action=ACTION_KEY, sample_log_prob=LOG_PROB_KEY, reward=("agents", "reward"),
                  done=("agents", "done"), terminated=("agents", "terminated"))
    loss.loss_mask_key = MASK_KEY  # masks every loss term; replaces the "auto" masks (shifted_valid, ...)
    return loss


def test_actor_writes_logits_value_action_and_log_prob():
    actor, _ = make_actor_critic("d2mav_a", **SMALL)
    td = _batch(actor)
    for key in (LOGITS_KEY, VALUE_KEY, ACTION_KEY, LOG_PROB_KEY):
        assert td.get(key).shape[:3] == (2, 3, 4)
    logp = torch.log_softmax(td[LOGITS_KEY], -1).gather(-1, td[ACTION_KEY].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(td[LOG_PROB_KEY], logp)


@pytest.mark.parametrize("name", ["d2mav_a", "d2mav"])
def test_ppo_loss_runs_the_trunk_once_and_trains_it_through_the_critic(name):
    torch.manual_seed(0)
    actor, critic = make_actor_critic(name, **SMALL)
    net = actor.module[0].module.net  # the network inside ActiveSlotsNet
    td = _batch(actor)
    td["agents", "state_value"] = torch.full_like(td["agents", "state_value"], 1e3)  # stale: must not be used
    loss = _loss(actor, critic)
    calls = []
    net.register_forward_hook(lambda *_: calls.append(1))
    out = loss(td)
    assert len(calls) == 1
    # The critic loss is the masked MSE of the *fresh* value...
    fresh = net(td[OBS_KEY], td[INTRUDERS_KEY], td[INTRUDER_MASK_KEY])[1]
    m = td[MASK_KEY].unsqueeze(-1)
    expected = ((fresh - td["agents", "value_target"]) ** 2)[m].mean()
    torch.testing.assert_close(out["loss_critic"], expected)
    # ...and its gradient reaches the shared weights.
    out["loss_critic"].backward()
    for p in [*net.trunk.parameters(), *net.own_encoder.parameters(), *net.head.parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0
    # Same total gradient as the plain arrangement that runs the network twice (critic = the body).
    net.zero_grad()
    total = lambda o: o["loss_objective"] + o["loss_critic"] + o["loss_entropy"]  # noqa: E731
    total(loss(td)).backward()
    shared = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    calls.clear()
    total(_loss(actor, actor.module[0])(td)).backward()
    assert len(calls) == 2  # the trap this arrangement avoids
    for a, b in zip(shared, [p.grad for p in net.parameters()]):
        torch.testing.assert_close(a, b)
    # Outside a loss (no_grad, e.g. GAE) the critic computes the value itself rather than trusting the td.
    with torch.no_grad():
        torch.testing.assert_close(critic(td.clone())[VALUE_KEY], fresh.detach())


def test_ppo_loss_with_every_slot_inactive_is_finite():
    actor, critic = make_actor_critic("d2mav_a", **SMALL)
    out = _loss(actor, critic)(_batch(actor, active=False))
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    assert torch.isfinite(total) and total == 0
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_rows_grouped_by_intruder_count_give_the_one_block_results_and_gradients(name):
    """Large batches run in groups of similar intruder count (ActiveSlotsNet): same outputs, same gradients
    as the network on one padded block, with less padding computed."""
    from atc_torchrl.models.policy import GROUP_MIN_ROWS, intruder_groups

    torch.manual_seed(0)
    actor, _ = make_actor_critic(name, **SMALL)
    body = actor.module[0].module
    n, k = GROUP_MIN_ROWS + 500, 12
    count = torch.poisson(torch.full((n,), 4.0)).clamp(max=k).long()
    imask = torch.arange(k) < count.unsqueeze(-1)
    obs, intr = torch.randn(n, 5), torch.randn(n, k, 7) * imask.unsqueeze(-1)
    active = torch.rand(n) < 0.9
    calls = []
    body.net.register_forward_hook(lambda m, args, out: calls.append(args[1].shape))
    logits, value = body(obs, intr, imask, active)
    assert len(calls) > 3 and sum(s[0] * s[1] for s in calls) < 0.7 * int(active.sum()) * int(count[active].max())
    (logits.sum() + (value ** 2).sum()).backward()
    grouped = [p.grad.clone() for p in body.parameters()]
    body.zero_grad()
    ref_logits, ref_value = body.net(obs[active], intr[active], imask[active])
    (ref_logits.sum() + (ref_value ** 2).sum()).backward()
    torch.testing.assert_close(logits[active], ref_logits)
    torch.testing.assert_close(value[active], ref_value)
    assert not logits[~active].any() and not value[~active].any()
    for a, b in zip(grouped, [p.grad for p in body.parameters()]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    order, groups = intruder_groups(count)
    assert sorted(order.tolist()) == list(range(n))
    for rows, (size, width) in zip(count[order].split([s for s, _ in groups]), groups):
        assert rows.numel() == size and width == rows.max() and (width == 0 or width < 2 * rows.min())  # padding < 2x


def test_bf16_autocast_runs_the_network_in_bf16_with_fp32_outputs():
    """algo.bf16: the trunk in bfloat16, the output layer in fp32 (PPO's ratio is not bf16 rounding)."""
    from atc_torchrl.utils.hardware import native_bf16, use_bf16

    assert use_bf16("auto") == native_bf16() and use_bf16(True) and not use_bf16(False)
    torch.manual_seed(0)
    net = make_net("d2mav_a", **SMALL)
    inputs = _inputs((64,), 6)
    ref_logits, ref_value = net(*inputs)
    dtypes = []
    net.trunk[0].register_forward_hook(lambda m, args, out: dtypes.append(out.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits, value = net(*inputs)
    assert dtypes == [torch.bfloat16] and logits.dtype == value.dtype == torch.float32
    assert not torch.equal(logits, ref_logits)  # bf16 was used...
    torch.testing.assert_close(logits, ref_logits, atol=0.05, rtol=0.05)  # ...and stays close
    torch.testing.assert_close(value, ref_value, atol=0.05, rtol=0.05)
