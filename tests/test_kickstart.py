"""Kickstarting from the rule scheduler (training/kickstart.py): the teacher's actions on the flat entries are
the rules' actions on the same states, the term pulls the policy towards them (and only it: zero advantages),
its weight anneals linearly to 0, and a bad teacher is one ConfigError."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from atc_torchrl import make_env
from atc_torchrl.config import AlgoConfig, to_train_config
from atc_torchrl.errors import ConfigError
from atc_torchrl.models import make_actor_critic
from atc_torchrl.models.rules import RulesPolicy
from atc_torchrl.training.kickstart import TEACHER_KEY, add_teacher_actions, kick_coef
from atc_torchrl.training.ppo import TRAIN_KEYS, make_loss, ppo_update
from tests.env_helpers import SHORT, action_td


def _states(features="relative", steps=25):
    """Flat valid entries of a few rules-flown steps of case C, and the rules' actions on them."""
    env = make_env(case="C", num_envs=2, aircraft=8, seed=2, compile=False, features=features,
                   reward={"change_psi": 0.01}, **SHORT)
    rules, td, rows, acts = RulesPolicy(), env.reset(), [], []
    for _ in range(steps):
        td = rules(td)
        mask = td["agents", "mask"]
        rows.append(td["agents"].select("observation", "intruders", "intruder_mask")[mask])
        acts.append(td["agents", "action"][mask])
        td = env.step_and_maybe_reset(action_td(env, td["agents", "action"]))[1]
    k = max(r["intruders"].shape[-2] for r in rows)
    pad = [r.apply(lambda x: torch.nn.functional.pad(x, (0, 0, 0, k - x.shape[-2])) if x.dim() == 3 else
                   torch.nn.functional.pad(x, (0, k - x.shape[-1])) if x.dtype == torch.bool else x) for r in rows]
    return torch.cat(pad), torch.cat(acts)


def test_teacher_actions_are_the_rules_actions_on_the_same_states():
    flat, expected = _states()
    assert len(expected) > 50 and (expected != 1).any()  # some advisories, not only holds
    add_teacher_actions(flat, "rules")
    assert torch.equal(flat[TEACHER_KEY], expected)


def test_the_kickstart_term_pulls_the_policy_to_the_teacher():
    torch.manual_seed(0)
    flat, _ = _states()
    add_teacher_actions(flat, "rules")
    n = flat.batch_size[0]
    flat.set("mask", torch.ones(n, dtype=torch.bool))
    flat.set("action", torch.randint(0, 3, (n,)))
    flat.set("action_log_prob", torch.full((n,), -1.0986))
    flat.set("advantage", torch.zeros(n, 1))  # the PPO objective pulls nowhere: only the kickstart term moves it
    flat.set("value_target", torch.zeros(n, 1))
    assert set(TRAIN_KEYS) <= set(flat.keys())
    algo = AlgoConfig(epochs=8, minibatch_size=64, entropy_coef=0.0, lr=3e-3)

    def agreement_after(kick):
        torch.manual_seed(1)
        actor, critic = make_actor_critic("d2mav_a", own_dim=8, int_dim=17, enc_dim=16, hidden_dim=32)
        loss = make_loss(actor, critic, algo)
        optim = torch.optim.Adam(loss.parameters(), lr=algo.lr)
        out = ppo_update(loss, optim, flat, algo, torch.Generator().manual_seed(0), kick=kick)
        with torch.no_grad():
            logits = actor.module[0](TensorDict(agents=flat.clone(), batch_size=[n]))["agents", "logits"]
        return float((logits.argmax(-1) == flat[TEACHER_KEY]).float().mean()), out

    base, out0 = agreement_after(0.0)
    kicked, out1 = agreement_after(1.0)
    assert "loss_kickstart" not in out0 and out1["loss_kickstart"] > 0
    assert kicked > 0.9 and kicked > base + 0.1


def test_the_weight_anneals_to_zero_and_a_bad_teacher_is_one_error():
    algo = AlgoConfig(kickstart="rules", kickstart_coef=2.0, kickstart_episodes=100)
    assert [kick_coef(algo, e) for e in (0, 50, 100, 400)] == [2.0, 1.0, 0.0, 0.0]
    assert kick_coef(AlgoConfig(), 0) == 0.0  # off by default
    floor = AlgoConfig(kickstart="rules", kickstart_coef=1.0, kickstart_final=0.2, kickstart_episodes=100)
    assert [round(kick_coef(floor, e), 6) for e in (0, 50, 100, 400)] == [1.0, 0.6, 0.2, 0.2]  # kept at the floor
    with pytest.raises(ConfigError, match="algo.kickstart = 'teacher'.*choose none, rules.*or imitation"):
        AlgoConfig(kickstart="teacher")
    with pytest.raises(ConfigError, match="kickstart=imitation.*set algo.imitation_episodes.*or init_from"):
        to_train_config({"algo": {"kickstart": "imitation"}})
    with pytest.raises(ConfigError, match="kickstart_episodes"):
        AlgoConfig(kickstart="rules", kickstart_episodes=0)
