"""env.features=relative: the same values for the same traffic on a rotated, moved and renumbered sector (no
route index), the selected intruders equal to their pairwise entries, the rules policy unchanged, a network
trained on them whose checkpoint evaluates, and one clear error for a bad value or a mismatch.
env.features=paper is the default and unchanged: tests/test_env*.py and tests/test_references_*.py guard it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import yaml

from atc_torchrl import make_env
from atc_torchrl.airspace import geo
from atc_torchrl.airspace.generator import generate_sector
from atc_torchrl.envs import features as F
from atc_torchrl.envs import physics as P
from atc_torchrl.envs.layout import STATE_KEYS
from atc_torchrl.envs.observation import encode, pairwise_relative, qualify
from atc_torchrl.errors import ConfigError
from atc_torchrl.models.baselines import RandomPolicy
from atc_torchrl.models.rules import RulesPolicy
from tests.conftest import TINY_CHECKPOINT, compose_config

SEED = 5  # a generated sector of short routes with crossings, merges, a diverge and turns
SHORT = dict(arrival_min_s=36.0, arrival_max_s=60.0, compile=False)
ANGLE, SHIFT = 1.1, np.array([40.0, -25.0])  # radians, nm


def moved_sector(tmp_path, order=None):
    """The generated sector rotated by ANGLE and moved by SHIFT in its local frame (routes in `order`), as a file."""
    sec = generate_sector(SEED)
    c, s = math.cos(ANGLE), math.sin(ANGLE)
    routes = []
    for i in order or range(sec.num_routes):
        xy = sec.waypoints_xy[i] @ np.array([[c, s], [-s, c]]) + SHIFT
        lat, lon = geo.aeqd_inverse(xy[:, 0], xy[:, 1], sec.center)
        routes.append({"name": sec.route_names[i], "waypoints": [[float(a), float(o)] for a, o in zip(lat, lon)]})
    path = tmp_path / f"moved{'_'.join(map(str, order or []))}.yaml"
    path.write_text(yaml.safe_dump({"name": "moved", "center": list(sec.center), "routes": routes}))
    return str(path), (c, s)


def play(env, policy, steps):
    """The observations of `steps` steps (episodes restart when done)."""
    td = env.reset()
    obs = []
    for _ in range(steps):
        td = env.step_and_maybe_reset(policy(td))[1]
        obs.append(td["agents"].select("observation", "intruders", "intruder_mask", "mask").clone())
    return obs


def test_a_bad_value_is_one_error():
    with pytest.raises(ConfigError, match=r"env.features = 'polar': choose one of \('paper', 'relative'\)"):
        make_env("A", features="polar")


def test_the_same_traffic_on_a_rotated_moved_sector_gives_the_same_features(tmp_path):
    """The same episodes (same draws, same actions) on the sector rotated and moved: every relative feature is
    the same (float rounding of the rotated geometry aside), and no column holds a route index."""
    path, _ = moved_sector(tmp_path)
    a = make_env(f"generated:{SEED}", num_envs=2, aircraft=10, seed=5, features="relative", **SHORT)
    b = make_env(path, num_envs=2, aircraft=10, seed=5, features="relative", **SHORT)
    obs_a, obs_b = play(a, RandomPolicy(seed=1), 40), play(b, RandomPolicy(seed=1), 40)
    assert a.observation_spec["agents", "intruders"].shape[-1] == F.INT_FEATURES_RELATIVE
    real = 0
    for x, y in zip(obs_a, obs_b):
        assert torch.equal(x["mask"], y["mask"]) and torch.equal(x["intruder_mask"], y["intruder_mask"])
        torch.testing.assert_close(x["observation"], y["observation"], atol=1e-5, rtol=0)
        torch.testing.assert_close(x["intruders"], y["intruders"], atol=2e-5, rtol=0)
        own, intr, imask = x["observation"][x["mask"]], x["intruders"][x["intruder_mask"]], x["intruder_mask"]
        assert (own[:, F.OWN_ROUTE] == 1).all() and set(intr[:, F.INT_ROUTE].tolist()) <= {0.0, 1.0}
        real += int(imask.sum())
    assert real > 200  # enough encounters to mean something


def test_renumbered_routes_give_the_same_features_and_the_paper_ones_do_not(tmp_path):
    """The same traffic state on the rotated sector with its routes in reverse order: the relative features
    are the same, the paper's route columns are not (they are route indices)."""
    n = generate_sector(SEED).num_routes
    path, (c, s) = moved_sector(tmp_path, order=list(range(n))[::-1])
    feats = {}
    for features in ("paper", "relative"):
        a = make_env(f"generated:{SEED}", num_envs=2, aircraft=10, seed=2, features=features, **SHORT)
        b = make_env(path, num_envs=2, aircraft=10, seed=2, features=features, **SHORT)
        play(a, RandomPolicy(seed=4), 30)
        st = a.state.clone()
        st["route"] = n - 1 - st["route"]
        st["pos"] = st["pos"] @ torch.tensor([[c, s], [-s, c]]) + torch.tensor(SHIFT, dtype=torch.float32)
        b.state = st
        feats[features] = a.observe()["agents"], b.observe()["agents"]
    x, y = feats["relative"]
    assert torch.equal(x["intruder_mask"], y["intruder_mask"]) and x["intruder_mask"].sum() > 10
    torch.testing.assert_close(x["observation"], y["observation"], atol=1e-5, rtol=0)
    torch.testing.assert_close(x["intruders"], y["intruders"], atol=2e-5, rtol=0)
    x, y = feats["paper"]
    assert not torch.equal(x["observation"][..., F.OWN_ROUTE], y["observation"][..., F.OWN_ROUTE])


def test_the_selected_intruders_are_their_pairwise_entries():
    """Both selections (slot order, closest K) are, entry for entry, the pairwise [E, M, M] features; the env's
    (compacted) observation is the same selection."""
    env = make_env(f"generated:{SEED}", num_envs=3, aircraft=12, seed=7, features="relative", **SHORT)
    policy = RandomPolicy(seed=2)
    td = env.reset()
    checked = 0
    for step in range(40):
        td = env.step_and_maybe_reset(policy(td))[1]
        if step % 8:
            continue
        st = {k: env.state.get(k) for k in STATE_KEYS}
        _, activef, pos = P.traffic(st)
        route, s, v, acc = st["route"], st["s"], st["v"], st["acc"]
        ref = pairwise_relative(env.sectors, route, s, v, acc, pos, activef)
        q, dist, own_dx, int_dx, _ = qualify(env.sectors, route, s, pos, activef, env.cfg.selection)
        for closest, k in ((False, env.k), (True, 3)):
            own, intr, maskf, index = encode(env.sectors, route, s, v, acc, activef, q, dist, own_dx, int_dx, k,
                                             closest, env.cfg.los_nm, "relative", pos)
            want = ref.gather(2, index.unsqueeze(-1).expand(*index.shape, ref.shape[-1])) * maskf.unsqueeze(-1)
            assert torch.equal(intr, want)
            checked += int(maskf.sum())
            if not closest:
                assert torch.equal(own, td["agents", "observation"])
                assert torch.equal(intr, td["agents", "intruders"])
    assert checked > 50


def test_the_rules_policy_plays_the_same_on_both_feature_sets():
    """The rules read only the columns both sets share (route equality, speeds, distances to the crossing):
    the same actions at every step, the same scores."""
    actions, stats = {}, {}
    for features in ("paper", "relative"):
        env = make_env(f"generated:{SEED}", num_envs=2, aircraft=8, seed=11, features=features, **SHORT)
        td = env.rollout(150, RulesPolicy(), break_when_any_done=False)
        actions[features], stats[features] = td["agents", "action"], td["next", "stats"][td["next", "done"][..., 0]]
    assert torch.equal(actions["paper"], actions["relative"])
    assert stats["paper"]["score"].numel() >= 2 and (stats["paper"] == stats["relative"]).all()
    assert (actions["paper"] != 1).any()  # the rules acted


def test_a_relative_network_trains_and_its_checkpoint_evaluates(tmp_path, capsys):
    """One tiny iteration on generated sectors at 1-3x traffic: the checkpoint records env.features, evaluate
    builds the matching env on a held-out sector, and asking for the other features is one error."""
    from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
    from atc_torchrl.commands.evaluate import main
    from atc_torchrl.training.trainer import train

    run = tmp_path / "run"
    train(compose_config([*TINY_CHECKPOINT, f"env.case=generated:{SEED}", "env.traffic=[1,3]",
                          "env.features=relative"]), run)
    torch.set_num_threads(1)
    last = run / "checkpoints" / "last.pt"
    net, cfg = network_from_checkpoint(load_checkpoint(last), last)
    assert cfg.env.features == "relative" and net.int_encoder[0].in_features == F.INT_FEATURES_RELATIVE
    argv = [f"checkpoint={last}", "env.case=generated:100000", "episodes=2", "num_envs=2", "progress=false"]
    assert main([*argv, f"out={tmp_path / 'eval'}"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["case"] == "generated:100000" and r["greedy"]["episodes"] == 2
    assert main([*argv, "env.features=paper", f"out={tmp_path / 'bad'}"]) == 2
    assert "the checkpoint's network reads env.features=relative" in capsys.readouterr().err
