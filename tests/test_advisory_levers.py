"""The advisory levers (envs/advisory.py, docs/advisories.md) on tiny hand-checkable episodes: the change
penalty is charged on a manoeuvre's onset only, the minimum interval keeps the advisory, a clearance holds a
target speed and reaches it at the A320's rate; play() counts the advisories flown; bad values are one
ConfigError; defaults touch nothing. Case A with 2 aircraft: both enter at step 0 (one per route), far apart.
No torch.compile (the defaults' graphs: tests/test_env*.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs

from atc_torchrl import make_env
from atc_torchrl.envs.advisory import features, lock_steps
from atc_torchrl.errors import ConfigError
from atc_torchrl.evaluation.rollout import play
from atc_torchrl.sim.dynamics import KT
from tests.env_helpers import ACC, DEC, HOLD, SHORT, action_td

RATE = 0.5 / KT  # the legacy model's 0.5 m/s^2 in kt/s
TWO = dict(case="A", aircraft=2, compile=False)


def fly(env, seq0, seq1=None):
    """Step slot 0 through the actions seq0 (slot 1: seq1, or hold) -> per step: (reward [2], observation,
    slot 0's TAS)."""
    env.reset()
    out = []
    for i, a in enumerate(seq0):
        b = HOLD if seq1 is None else seq1[i]
        nxt = env.step(action_td(env, torch.tensor([[a, b]])))["next"]
        out.append((nxt["agents", "reward"][0, :, 0].clone(), nxt, float(env.state["v"][0, 0])))
    return out


def test_defaults_observe_and_update_nothing_new():
    env = make_env(**TWO)
    td = env.reset()
    assert "prev_action" not in td["agents"].keys() and "target_v" not in td["agents"].keys()
    fly(env, [DEC, DEC, ACC])
    assert (env.state["prev_action"] == HOLD).all() and (env.state["target_v"] == 0).all()


def test_change_penalty_only_on_a_manoeuvres_onset():
    seq = [HOLD, DEC, DEC, HOLD, ACC, DEC, HOLD, HOLD]
    onset = [0, 1, 0, 0, 1, 1, 0, 0]  # a non-hold other than the last advisory; back to hold is free
    base = fly(make_env(**TWO), seq)
    lever = fly(make_env(**TWO, reward={"change_psi": 0.25}), seq)
    for (r0, _, _), (r1, nxt, _), o in zip(base, lever, onset):
        assert torch.allclose(r1 - r0, torch.tensor([-0.25 * o, 0.0]), atol=1e-6)  # same flight, psi unchanged
    assert nxt["agents", "prev_action"][0].tolist() == [HOLD, HOLD]


@pytest.mark.parametrize("interval,n", [(0.0, 0), (5.0, 0), (12.0, 0), (12.5, 1), (30.0, 2), (36.0, 2), (37.0, 3)])
def test_lock_steps(interval, n):
    env = make_env(**TWO, advisory_min_interval_s=interval)
    assert lock_steps(env.cfg) == n


def test_min_interval_keeps_the_advisory():
    """36 s = 3 steps: a change at step t stands through t + 2 (hold after decelerate is a change too)."""
    asked = [DEC, HOLD, ACC, HOLD, DEC, DEC, DEC, HOLD]
    flown = [DEC, DEC, DEC, HOLD, HOLD, HOLD, DEC, DEC]
    lever = fly(make_env(**TWO, advisory_min_interval_s=36.0), asked)
    ref_env = make_env(**TWO)
    ref = fly(ref_env, flown)
    lock_left = [1.0, 0.5, 0.0] * 2 + [1.0, 0.5]  # the observation's advisory columns: lock left / 2 steps
    for (r1, nxt, _), (r0, ref_nxt, _), a, left in zip(lever, ref, flown, lock_left):
        assert int(nxt["agents", "prev_action"][0, 0]) == a
        own = nxt["agents", "observation"]
        assert torch.equal(own[..., :5], ref_nxt["agents", "observation"])  # the paper's columns, then 3 more
        assert own[0, 0, 5:].tolist() == [a - HOLD, left, 0.0]
        assert torch.equal(r1, r0)  # the flown advisories are rewarded (psi), not the policy's
    assert int(nxt["stats", "speed_changes"]) == int(ref_nxt["stats", "speed_changes"]) == 5


def test_clearance_holds_a_target_speed_and_reaches_it_at_the_rate():
    env = make_env(**TWO, advisory="clearance", advisory_step_kt=20.0)
    v0 = env.dynamics.tas_init
    got = fly(env, [DEC, HOLD, HOLD, ACC, ACC, HOLD, HOLD])
    target = [v0 - 20, v0 - 20, v0 - 20, v0, v0 + 20, v0 + 20, v0 + 20]
    d = RATE * 12.0  # kt in one 12 s step
    speed = [v0 - d, v0 - 20, v0 - 20, v0 - 20 + d, v0 - 20 + 2 * d, v0 - 20 + 3 * d, v0 + 20]
    for (_, nxt, v_got), tv, v in zip(got, target, speed):
        assert (nxt["agents", "target_v"][0, 0].item(), v_got) == pytest.approx((tv, v), abs=1e-3)
    assert env.state["v"][0, 1].item() == pytest.approx(v0)  # held from entry: no target change
    # the envelope bounds the target
    fly(env, [ACC] * 12)
    assert env.state["target_v"][0, 0].item() == pytest.approx(env.dynamics.tas_max, abs=1e-3)


def test_clearance_with_min_interval_holds_the_clearance():
    env = make_env(**TWO, advisory="clearance", advisory_min_interval_s=36.0)
    v0 = env.dynamics.tas_init
    got = fly(env, [DEC, DEC, DEC, DEC])
    assert [int(n["agents", "prev_action"][0, 0]) for _, n, _ in got] == [DEC, HOLD, HOLD, DEC]
    assert [round(n["agents", "target_v"][0, 0].item() - v0, 3) for _, n, _ in got] == [-20, -20, -20, -40]
    assert int(got[-1][1]["stats", "speed_changes"]) == 2


def test_clearance_records_one_spd_per_clearance():
    env = make_env(**TWO, advisory="clearance")
    env.sim.recording = True
    fly(env, [DEC, HOLD, HOLD, ACC])
    spd = [(t, c) for t, c in env.sim.log if c.startswith("SPD")]
    cas = env.dynamics.cas(env.dynamics.tas_init - 20)
    assert [t for t, _ in spd] == [0.0, 36.0] and spd[0][1].endswith(f"{cas:.4f}")


class Alternate(TensorDictModuleBase):
    """Decelerate and accelerate in turn, every aircraft: a new manoeuvre each step unless the env holds it."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys, self.t = [("agents", "mask")], [("agents", "action")], 0

    def forward(self, td):
        self.t += 1
        td.set(("agents", "action"), torch.full_like(td.get(("agents", "mask")), DEC if self.t % 2 else ACC,
                                                     dtype=torch.long))
        return td


def test_play_counts_the_advisories_flown():
    free = play(make_env(**TWO, **SHORT), Alternate(), 1, progress=False)
    assert free["speed_manoeuvres"] == free["speed_changes"]  # every step a new one
    held = play(make_env(**TWO, **SHORT, advisory_min_interval_s=36.0), Alternate(), 1, progress=False)
    m, c = held["speed_manoeuvres"][0], held["speed_changes"][0]
    assert c <= 3 * m < c + 3 * 2  # runs of 3 steps, the last cut short at the goal


def test_specs_features_and_old_states():
    env = make_env(**TWO, num_envs=2, advisory="clearance", advisory_min_interval_s=36.0, reward={"change_psi": 0.1})
    check_env_specs(env)
    obs = env.reset()
    f = features(obs["agents", "prev_action"], obs["agents", "advisory_lock"], obs["agents", "target_v"],
                 env.state["v"], lock_steps(env.cfg), 100.0)
    assert f.shape == (2, 2, 3) and (f == 0).all()  # hold, free, no clearance yet
    saved = env.state_dict()
    for k in ("prev_action", "advisory_lock", "target_v"):  # a state saved before the levers
        del saved["state"][k]
    env.load_state_dict(saved)
    assert (env.state["prev_action"] == HOLD).all()


@pytest.mark.parametrize("kw,field", [
    ({"advisory": "target"}, "env.advisory"), ({"advisory_step_kt": 0}, "env.advisory_step_kt"),
    ({"advisory_step_kt": float("nan")}, "env.advisory_step_kt"),
    ({"advisory_min_interval_s": -12}, "env.advisory_min_interval_s"),
    ({"advisory_min_interval_s": "36"}, "env.advisory_min_interval_s"),
    ({"reward": {"change_psi": -0.1}}, "env.reward.change_psi"),
])
def test_bad_values(kw, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        make_env(**TWO, **kw)


def test_bluesky_flies_the_same_clearances():
    """40 steps of random clearances (70 % hold) on case B, both simulators: the parity tolerances of
    tests/test_bluesky.py (0.1 nm, 0.2 kt)."""
    pytest.importorskip("bluesky")
    kw = dict(case="B", aircraft=4, seed=3, on_los="continue", advisory="clearance", **SHORT)
    envs = make_env(simulator="vector", **kw), make_env(simulator="bluesky", **kw)
    for env in envs:
        env.reset()
    g = torch.Generator().manual_seed(3)
    pos_err = speed_err = 0.0
    for _ in range(40):
        a = torch.randint(0, 3, (1, 4), generator=g)
        a = torch.where(torch.rand(1, 4, generator=g) < 0.7, HOLD, a)
        for env in envs:
            env.step(action_td(env, a))
        vec, blue = (env.state for env in envs)
        assert torch.equal(envs[0].active, envs[1].active)
        both = envs[0].active
        pos_err = max(pos_err, float((vec["pos"] - blue["pos"]).norm(dim=-1)[both].max()))
        speed_err = max(speed_err, float((vec["v"] - blue["v"]).abs()[both].max()))
    print(f"clearances, vector vs BlueSky: max position error {pos_err:.4f} nm, speed error {speed_err:.4f} kt")
    assert pos_err < 0.1 and speed_err < 0.2
    assert (vec["target_v"] > 0).any() and torch.equal(vec["target_v"], blue["target_v"])
