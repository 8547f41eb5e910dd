"""Training with the advisory levers (envs/advisory.py, docs/advisories.md): with a lever on the observation
gains the advisory state's 3 ownship columns (both feature sets; the paper's 5 columns unchanged, so the
scripted policies act alike), the network's widths follow them into the checkpoint and its evaluation, a
checkpoint played with the other setting is one error, PPO leaves out the steps the env overrode, and the
oracle refuses levers it cannot plan. Tiny: case B with 4 aircraft, no torch.compile."""

from __future__ import annotations

import json

import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.envs import features as F
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError
from atc_torchrl.models.rules import RulesPolicy
from atc_torchrl.training.ppo import valid_entries
from tests.conftest import TINY_CHECKPOINT, compose_config
from tests.env_helpers import HOLD, SHORT, action_td
from tests.test_references_ppo import _train_batch


@pytest.mark.parametrize("features", ["paper", "relative"])
def test_a_lever_appends_the_advisory_columns_and_the_rules_act_alike(features):
    """change_psi only scores, so both envs fly the same: the first 5 columns bit-identical, then the
    advisory in force, the lock left (none: 0) and the target gap (none: 0), zero on empty slots."""
    kw = dict(case="B", num_envs=2, aircraft=4, seed=1, compile=False, features=features, **SHORT)
    plain, lever = make_env(**kw), make_env(**kw, reward={"change_psi": 0.1})
    assert lever.observation_spec["agents", "observation"].shape[-1] == F.widths(features, True)[0] == 8
    rules, g = RulesPolicy(), torch.Generator().manual_seed(1)
    a, b = plain.reset(), lever.reset()
    for _ in range(20):
        own, mask = b["agents", "observation"], b["agents", "mask"]
        assert own.shape[-1] == 8 and torch.equal(own[..., :5], a["agents", "observation"])
        assert torch.equal(own[..., F.OWN_ADVICE], (b["agents", "prev_action"] - HOLD) * mask)
        assert (own[..., F.OWN_LOCK:] == 0).all()
        act = rules(a.clone())["agents", "action"]
        assert torch.equal(act, rules(b.clone())["agents", "action"])  # the rules read the first 5 columns
        act = torch.where(torch.rand(act.shape, generator=g) < 0.3, torch.randint(0, 3, act.shape, generator=g), act)
        a, b = (env.step_and_maybe_reset(action_td(env, act))[1] for env in (plain, lever))


def test_ppo_leaves_out_the_overridden_steps():
    rng = torch.Generator().manual_seed(3)
    mask = torch.rand(2, 6, 3, generator=rng) < 0.7
    batch = _train_batch(2, 6, 3, 2, rng, mask)
    base = valid_entries(batch.clone())
    free = batch.clone()
    free["agents"].set("advisory_lock", torch.zeros(2, 6, 3, dtype=torch.long))
    assert (valid_entries(free) == base).all()  # no interval: every lock 0, the same entries bit for bit
    lock = torch.randint(0, 3, (2, 6, 3), generator=rng)
    batch["agents"].set("advisory_lock", lock)
    flat = valid_entries(batch)
    keep = mask & (lock == 0)
    assert 0 < flat.batch_size[0] == int(keep.sum()) < base.batch_size[0]
    assert torch.equal(flat["action"], batch["agents", "action"][keep])
    assert abs(float(flat["advantage"].mean())) < 1e-5  # normalised over the entries trained on


def test_the_oracle_refuses_the_levers_it_cannot_plan():
    from atc_torchrl.oracle import OraclePolicy

    kw = dict(case="A", aircraft=2, compile=False)
    OraclePolicy().bind_env(make_env(**kw, reward={"change_psi": 0.1}))  # reward only: fine
    for lever in ({"advisory": "clearance"}, {"advisory_min_interval_s": 36.0}):
        with pytest.raises(ConfigError, match="policy=oracle plans per-step advisories.*leave env.advisory"):
            OraclePolicy().bind_env(make_env(**kw, **lever))


def test_a_lever_network_trains_and_its_checkpoint_evaluates(tmp_path, capsys):
    """One tiny iteration with clearances, a 36 s interval and change_psi: the network reads 8 ownship
    columns, evaluate plays the checkpoint's levers, and turning them off (or on, for a checkpoint trained
    without) is one error."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.commands.evaluate import main
    from atc_torchrl.commands.policy_source import check_advisory
    from atc_torchrl.training.trainer import train

    run = tmp_path / "run"
    train(compose_config([*TINY_CHECKPOINT, "env.case=B", "env.advisory=clearance",
                          "env.advisory_min_interval_s=36", "env.reward.change_psi=0.01"]), run)
    torch.set_num_threads(1)
    last = run / "checkpoints" / "last.pt"
    net, cfg = network_from_checkpoint(load_checkpoint(last), last)
    assert cfg.env.advisory == "clearance" and net.own_encoder[0].in_features == 8
    assert (run / "csv" / "run" / "scalars" / "overridden_fraction.csv").is_file()  # the steps not trained on
    argv = [f"checkpoint={last}", "episodes=1", "num_envs=1", "progress=false"]
    assert main([*argv, f"out={tmp_path / 'eval'}"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["greedy"]["episodes"] == 1
    off = ["env.advisory=step", "env.advisory_min_interval_s=0", "env.reward.change_psi=0"]
    assert main([*argv, *off, f"out={tmp_path / 'bad'}"]) == 2
    assert "the checkpoint's network was trained with (env.advisory=clearance" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"advisory levers \(env.reward.change_psi=0.1\).*every lever off"):
        check_advisory(EnvConfig.from_dict({"reward": {"change_psi": 0.1}}), EnvConfig())
