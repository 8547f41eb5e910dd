"""The fast advisory path (models.inference.Advisor) gives exactly LogitsPolicy's greedy actions on real
observations: sectors of cases A and C filled to 30 and 100 aircraft, flown on by the Advisor's own advice.
Eager on every shape of those sectors; compiled (one graph per bucket, seconds of compile each) on one sector:
its full traffic (all slots, no gather) and a half-full one (gathered rows)."""

import pytest
import torch
from tensordict import TensorDict

from atc_torchrl import make_env
from atc_torchrl.evaluation.rollout import LogitsPolicy
from atc_torchrl.models import make_net
from atc_torchrl.models.inference import Advisor, row_bucket, width_bucket

KEYS = ("observation", "intruders", "intruder_mask", "mask")


@pytest.fixture(scope="module")
def net():
    """The paper's widths (the shapes the compiled graph is built for), its head's bias centred on a full
    sector's logits: a fresh network's logits barely depend on the observation (its greedy action would be 0
    everywhere, and a wrong row or slot would not show); centred, the action varies from aircraft to aircraft."""
    torch.manual_seed(0)
    net = make_net("d2mav_a").eval()
    _, full = observations("C", 30, Advisor(net, compile=False), held=1)
    with torch.no_grad():
        logits, _ = net(*(full[0]["agents", k][0] for k in KEYS[:3]))
        net.head.bias[: logits.shape[-1]] -= logits.mean(0)
    return net


def observations(case, aircraft, advisor, held=8):
    """The sector's observations while it fills up (dense arrivals), then `held` steps at full traffic."""
    env = make_env(case, num_envs=1, aircraft=aircraft, seed=1, arrival_min_s=12.0, arrival_max_s=24.0,
                   on_los="continue", compile=False)
    td, ramp, full = env.reset(), [], []
    while not bool(td["done"]) and len(full) < held:
        (full if int(td["agents", "mask"].sum()) == aircraft else ramp).append(td.clone())
        td = env.step(advisor.advise(td))["next"]
    assert len(full) == held, "the sector never held every aircraft at once"
    return ramp, full


def actions(advisor, td):
    return advisor(*(td["agents", k] for k in KEYS))


@pytest.mark.parametrize("case", ["A", "C"])
@pytest.mark.parametrize("aircraft", [30, 100])
def test_eager_equal_to_logits_policy(net, case, aircraft):
    policy, eager = LogitsPolicy(net, greedy=True), Advisor(net, compile=False)
    ramp, full = observations(case, aircraft, eager)
    for td in ramp[::3] + full:  # every shape (rows 1..N, widths 1..K) of the ramp, both paths (gather, all slots)
        assert torch.equal(actions(eager, td), policy(td.clone())["agents", "action"])


def test_compiled_equal_to_logits_policy(net):
    aircraft = 100
    policy, fast = LogitsPolicy(net, greedy=True), Advisor(net)
    ramp, full = observations("C", aircraft, Advisor(net, compile=False), held=2)
    half = min(ramp, key=lambda td: abs(int(td["agents", "mask"].sum()) - aircraft // 2))
    assert row_bucket(int(half["agents", "mask"].sum())) < aircraft  # the Advisor gathers its rows
    for td in full + [half, full[0]]:  # full[0] again: its graph is reused, not compiled anew
        want = policy(td.clone())["agents", "action"]
        assert torch.equal(actions(fast, td), want)
        assert len(want[td["agents", "mask"]].unique()) > 1  # mixed actions: a wrong row or slot shows
    keys = list(fast._graphs)  # (slots, K, rows, intruder columns)
    assert any(rows == slots for slots, _, rows, _ in keys) and any(rows < slots for slots, _, rows, _ in keys)
    assert len(keys) <= 3  # (rows, width) buckets, not one graph per observation


def test_empty_and_batched(net):
    eager = Advisor(net, compile=False)
    obs = TensorDict({k: torch.zeros(3, 4, *s, dtype=torch.bool if k.endswith("mask") else torch.float32)
                      for k, s in zip(KEYS, [(5,), (6, 7), (6,), ()])}, batch_size=[3, 4])
    assert torch.equal(eager(*(obs[k] for k in KEYS)), torch.zeros(3, 4, dtype=torch.long))  # no aircraft: all 0
    g = torch.Generator().manual_seed(0)
    obs["mask"] = torch.rand(3, 4, generator=g) > 0.3
    obs["observation"] = torch.rand(3, 4, 5, generator=g)
    obs["intruder_mask"][..., :2] = torch.rand(3, 4, 2, generator=g) > 0.5  # real intruders packed first
    obs["intruders"] = torch.rand(3, 4, 6, 7, generator=g) * obs["intruder_mask"].unsqueeze(-1)
    td = TensorDict({"agents": obs}, batch_size=[3])
    ref = LogitsPolicy(net, greedy=True)(td.clone())["agents", "action"]
    assert torch.equal(eager(*(obs[k] for k in KEYS)), ref)


def test_buckets():
    assert [width_bucket(w, 20) for w in (0, 1, 2, 3, 5, 9, 17, 20)] == [1, 1, 2, 4, 8, 16, 20, 20]
    assert [row_bucket(n) for n in (1, 8, 9, 30, 64, 65, 100, 1500)] == [8, 8, 16, 32, 64, 72, 104, 1536]
    assert all(0 <= row_bucket(n) - n < max(8, n / 8) for n in range(1, 3000))  # padding <= 12.5 % (or 7 rows)
