"""Imitation of the oracle (training/imitation.py): returns are cut at each slot's episode end, the labels are
the oracle's advisories (its tracker's where the student flies off its plan), fitting pulls the network to them
and the critic to the returns, and pretrain() leaves weights that evaluate as a checkpoint and teach as the
kickstart's "imitation"."""

from __future__ import annotations

import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.config import to_train_config
from atc_torchrl.errors import ConfigError
from atc_torchrl.models import make_actor_critic
from atc_torchrl.models.baselines import ConstantPolicy
from atc_torchrl.oracle.policy import OraclePolicy
from atc_torchrl.sim.base import HOLD
from atc_torchrl.training.imitation import (
    LABEL, RETURN, discounted_returns, fit, gather, pretrain, start_network,
)
from atc_torchrl.training.kickstart import TEACHER_KEY, add_teacher_actions
from atc_torchrl.training.ppo import make_loss

ENV = dict(case="generated", aircraft=5, traffic=2, features="relative", compile=False)


def test_discounted_returns_stop_at_each_slots_episode_end():
    r = [torch.tensor([[1.0, 2.0]]), torch.tensor([[1.0, 2.0]]), torch.tensor([[1.0, 2.0]])]
    d = [torch.tensor([[False, True]]), torch.tensor([[False, False]]), torch.tensor([[True, True]])]
    g = discounted_returns(r, d, 0.5)
    assert torch.allclose(torch.stack(g)[:, 0, 0], torch.tensor([1.75, 1.5, 1.0]))
    assert torch.allclose(torch.stack(g)[:, 0, 1], torch.tensor([2.0, 3.0, 2.0]))  # slot 1: a new episode at t=1


def test_labels_are_the_oracles_and_the_fit_learns_them():
    data = gather(make_env(num_envs=2, seed=3, **ENV), OraclePolicy(), 2, 0.99)
    labels = data.get(LABEL)
    assert data.batch_size[0] > 100 and (labels != HOLD).any() and data.get(RETURN).shape == (len(labels), 1)
    cfg = to_train_config({"env": ENV, "algo": {"minibatch_size": 256}})
    loss = make_loss(*make_actor_critic(cfg.model.name, **cfg.model.net_kwargs()), cfg.algo)
    first = fit(loss, data, 1, 256, 1e-3, torch.Generator().manual_seed(0))
    last = fit(loss, data, 6, 256, 1e-3, torch.Generator().manual_seed(0))
    assert last["cross_entropy"] < first["cross_entropy"] and last["agreement"] > 0.8
    assert last["value_mse"] < first["value_mse"]


def test_dagger_labels_track_the_plan_where_the_student_strays():
    # the student holds everywhere; the oracle's plan does not, so its tracker's labels ask for speed changes
    data = gather(make_env(num_envs=2, seed=3, **ENV), OraclePolicy(), 2, 0.99, student=ConstantPolicy(HOLD))
    assert (data.get(LABEL) != HOLD).float().mean() > 0.05


def test_pretrain_saves_weights_that_load_as_a_checkpoint(tmp_path):
    cfg = to_train_config({"env": ENV, "threads": 1, "algo": {"imitation_episodes": 2, "imitation_rounds": 2,
                                                               "imitation_epochs": 1, "imitation_envs": 2}})
    loss = make_loss(*make_actor_critic(cfg.model.name, **cfg.model.net_kwargs()), cfg.algo)
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    report = pretrain(loss, cfg, tmp_path)
    assert 0 <= report["agreement"] <= 1
    path = tmp_path / "checkpoints" / "imitation.pt"
    net, saved = network_from_checkpoint(load_checkpoint(path), path)
    assert saved.algo.imitation_episodes == 2
    assert any(not torch.equal(before[k], v) for k, v in loss.state_dict().items())
    # the kickstart teacher "imitation" is that network's greedy action on the same entries
    flat = gather(make_env(num_envs=1, seed=4, **ENV), OraclePolicy(), 1, 0.99)[:200]
    add_teacher_actions(flat, "imitation", tmp_path)
    logits = net(flat["observation"], flat["intruders"], flat["intruder_mask"].bool())[0]
    assert torch.equal(flat[TEACHER_KEY], logits.argmax(-1))
    with pytest.raises(ConfigError, match="imitation.pt is missing"):
        add_teacher_actions(flat, "imitation", tmp_path / "elsewhere")


def test_a_run_from_init_from_weights_keeps_them_as_the_imitation_teacher(tmp_path):
    cfg = to_train_config({"env": ENV, "algo": {"kickstart": "imitation"}, "init_from": "x.pt"})
    loss = make_loss(*make_actor_critic(cfg.model.name, **cfg.model.net_kwargs()), cfg.algo)
    start_network(loss, cfg, tmp_path)  # (the Trainer has loaded init_from's weights into loss before)
    saved = load_checkpoint(tmp_path / "checkpoints" / "imitation.pt")
    assert saved["imitation"] == {"from": "x.pt"}
    assert all(torch.equal(v, saved["loss"][k]) for k, v in loss.state_dict().items())
