"""The non-learned references of the evaluation CLI: the rule-based scheduler (policy=rules, any simulator)
and BlueSky's own MVP conflict resolution restricted to speed (policy=mvp, env.bluesky.resolution=mvp_speed)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from atc_torchrl import make_env
from atc_torchrl.envs import features as F
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError
from atc_torchrl.commands.evaluate import main as eval_main
from atc_torchrl.evaluation.rollout import ConstantPolicy, play
from atc_torchrl.models import RulesPolicy
from atc_torchrl.sim.base import ACCELERATE, DECELERATE, HOLD
from atc_torchrl.sim.dynamics import KT

CROSS = Path(__file__).resolve().parent / "data" / "cross.yaml"


def speed(kt):
    return (kt - F.SPEED_MIN_KT) / (F.SPEED_MAX_KT - F.SPEED_MIN_KT)


def features(own_rows, intruder_rows):
    """One episode: ownship rows (route, speed kt) and per-ownship intruder rows (route, speed kt, own_dx nm,
    int_dx nm, slot); -> the policy's input TensorDict [1]."""
    m, k = len(own_rows), max(1, max(len(r) for r in intruder_rows))
    own = torch.zeros(1, m, F.OWN_FEATURES)
    intr = torch.zeros(1, m, k, F.INT_FEATURES)
    imask = torch.zeros(1, m, k, dtype=torch.bool)
    for i, (route, v) in enumerate(own_rows):
        own[0, i, F.OWN_ROUTE], own[0, i, F.OWN_SPEED] = route / F.ROUTE_SCALE, speed(v)
        own[0, i, F.OWN_D_GOAL], own[0, i, F.OWN_LOS] = 1.0, F.LOS_NM / F.DIST_SCALE_NM
        for j, (route_i, v_i, own_dx, int_dx) in enumerate(intruder_rows[i]):
            intr[0, i, j, F.INT_ROUTE], intr[0, i, j, F.INT_SPEED] = route_i / F.ROUTE_SCALE, speed(v_i)
            intr[0, i, j, F.INT_OWN_D_X] = own_dx / F.DIST_SCALE_NM
            intr[0, i, j, F.INT_INT_D_X] = int_dx / F.DIST_SCALE_NM
            intr[0, i, j, F.INT_DIST] = abs(own_dx) / F.DIST_SCALE_NM
            imask[0, i, j] = True
    agents = TensorDict({"observation": own, "intruders": intr, "intruder_mask": imask,
                         "mask": torch.ones(1, m, dtype=torch.bool)}, [1, m])
    return TensorDict({"agents": agents}, [1])


def actions(td):
    return RulesPolicy()(td).get(("agents", "action"))[0].tolist()


def test_rules_valid_actions_and_empty_slots_hold():
    """Random features everywhere, half the slots empty: actions are long in {0, 1, 2}, empty slots hold, and
    features behind the intruder mask change nothing."""
    g = torch.Generator().manual_seed(0)
    e, m, k = 4, 12, 6
    own = torch.rand(e, m, 5, generator=g)
    intr = torch.rand(e, m, k, 7, generator=g) * 0.6 - 0.2  # distances -20..40 nm: near enough to matter
    intr[..., F.INT_SPEED] = torch.rand(e, m, k, generator=g)
    imask, mask = torch.rand(e, m, k, generator=g) < 0.6, torch.rand(e, m, generator=g) < 0.5
    td = TensorDict({"agents": TensorDict({"observation": own, "intruders": intr, "intruder_mask": imask,
                                           "mask": mask}, [e, m])}, [e])
    a = RulesPolicy()(td.clone()).get(("agents", "action"))
    assert a.dtype == torch.long and a.shape == (e, m) and ((a >= 0) & (a <= 2)).all()
    assert (a[~mask] == HOLD).all() and (a[mask] != HOLD).any()  # the random traffic does make it act
    garbage = td.clone()
    garbage["agents", "intruders"] = torch.where(imask.unsqueeze(-1), intr, torch.randn(e, m, k, 7, generator=g))
    assert torch.equal(RulesPolicy()(garbage).get(("agents", "action")), a)


def test_rules_in_trail_follower_decelerates():
    """Same route, 4 nm apart, the follower faster: it decelerates; the leader, nothing ahead, draws away."""
    td = features([(0, 400.0), (0, 420.0)],
                  [[(0, 420.0, -4.0, 0.0)], [(0, 400.0, 4.0, 0.0)]])  # slot 0 leads (the gap is signed)
    assert actions(td) == [ACCELERATE, DECELERATE]
    far = features([(0, 400.0), (0, 420.0)], [[(0, 420.0, -30.0, 0.0)], [(0, 400.0, 30.0, 0.0)]])
    assert actions(far) == [HOLD, HOLD]


def test_rules_crossing_later_arrival_decelerates():
    """Two routes, both 20-21 nm from their intersection at 400 kt: the later decelerates, the earlier
    accelerates; 30 nm apart in time, or both past the crossing, or 100 nm out: nobody acts."""
    td = features([(0, 400.0), (1, 400.0)], [[(1, 400.0, 21.0, 20.0)], [(0, 400.0, 20.0, 21.0)]])
    assert actions(td) == [DECELERATE, ACCELERATE]
    apart = features([(0, 400.0), (1, 400.0)], [[(1, 400.0, 50.0, 20.0)], [(0, 400.0, 20.0, 50.0)]])
    assert actions(apart) == [HOLD, HOLD]
    early = features([(0, 400.0), (1, 400.0)], [[(1, 400.0, 101.0, 100.0)], [(0, 400.0, 100.0, 101.0)]])
    assert actions(early) == [HOLD, HOLD]
    passed = features([(0, 400.0), (1, 400.0)], [[(1, 400.0, -2.0, -1.0)], [(0, 400.0, -1.0, -2.0)]])
    assert actions(passed) == [HOLD, HOLD]


def test_rules_beats_hold_on_case_a():
    """Fixed seed, deterministic policy and simulator: the same 6 episodes every run, so this cannot flake.
    Always-hold loses aircraft at A's 18 deg crossing (scores 14.0 of 20 on these, measured); the rules 20."""
    def score(policy):
        env = make_env("A", num_envs=6, aircraft=20, seed=11, compile=False)
        return torch.tensor(play(env, policy, 6, progress=False)["score"], dtype=torch.float).mean().item()

    rules, hold = score(RulesPolicy()), score(ConstantPolicy(HOLD))
    assert rules >= hold + 3.0, (rules, hold)


def test_mvp_refused_off_bluesky(capsys):
    assert eval_main(["policy=mvp", "case=A", "episodes=1", "progress=false"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: policy=mvp") and "simulator=bluesky" in err[0], err
    with pytest.raises(ConfigError, match="needs env.simulator=bluesky"):
        EnvConfig.from_dict({"bluesky": {"resolution": "mvp_speed"}})
    with pytest.raises(ConfigError, match="choose one of"):
        EnvConfig.from_dict({"simulator": "bluesky", "bluesky": {"resolution": "mvp"}})


def _bluesky_or_skip():
    try:
        import bluesky  # noqa: F401
    except ImportError:
        if os.environ.get("ATC_REQUIRE_BLUESKY") == "1":  # CI installs BlueSky (as tests/test_bluesky.py)
            raise
        pytest.skip('BlueSky not installed (pip install -e ".[bluesky]")')


def test_mvp_speed_turns_mvp_on_and_leaves_speed_to_bluesky():
    """tests/data/cross.yaml, 2 aircraft entering together 30 nm before their 90 deg crossing: held, they meet
    in LOS (and every hold sends a SPD). With resolution=mvp_speed BlueSky's resolution is MVP, speed only,
    no SPD is sent, MVP changes their speeds and gives them their own back after the crossing: no LOS."""
    _bluesky_or_skip()
    from bluesky.traffic.asas import ConflictResolution

    def episode(resolution):
        env = make_env(str(CROSS), simulator="bluesky", aircraft=2, seed=0, bluesky={"resolution": resolution})
        td, bs, cas = env.reset(), env.sim.bs, []
        while True:  # env.step, not step_and_maybe_reset: the log and the aircraft are this episode's
            out = env.step(ConstantPolicy(HOLD)(td))
            cas += (bs.traf.cas / KT).tolist()
            if out.get(("next", "done")).all():
                break
            td = step_mdp(out)
        stats = out.get(("next", "stats"))
        spd = [c for _, c in env.sim.log if c.startswith("SPD")]
        return env, stats, torch.tensor(cas), spd

    env, stats, cas, spd = episode("none")
    assert ConflictResolution.selected() is ConflictResolution  # RESO OFF
    assert stats["los_pairs"].item() == 1 and spd
    env, stats, cas, spd = episode("mvp_speed")
    cr = env.sim.bs.traf.cr
    assert ConflictResolution.selected().__name__ == "MVP"
    assert (cr.swresohoriz, cr.swresospd, cr.swresohdg, cr.swresovert) == (True, True, False, False)
    assert not spd
    assert stats["los_pairs"].item() == 0 and stats["bluesky_los_pairs"].item() == 0 and stats["score"].item() == 2
    init = env.sim.commands.dynamics.cas_init_kt
    # MVP moved the speeds (measured: one to 232 kt, the other to 270), then gave their own speed back
    assert (cas - init).abs().max() > 10 and abs(cas[-1] - init) < 0.1, (cas.min(), cas.max(), cas[-1])
