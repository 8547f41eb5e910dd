"""The controller's metrics (evaluation/metrics.py, the env's departed / delay_ds / tas_change_dkt stats) on
cases worked by hand: two aircraft crossing at their midpoints (tests/data/cross.yaml), always-hold and
always-decelerate, and BlueSky's pairwise minimum (its 1 s track, not the chord). Tiny: no torch.compile.
BlueSky's commanded speed changes (MVP's) are tested in tests/test_bluesky.py (one BlueSky init a process)."""

from __future__ import annotations

import csv
import json
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from atc_torchrl import make_env
from atc_torchrl.commands.evaluate import main
from atc_torchrl.evaluation.evaluate import evaluate_policy
from atc_torchrl.evaluation.metrics import KEYS
from atc_torchrl.evaluation.rollout import play
from atc_torchrl.models.baselines import ConstantPolicy
from atc_torchrl.sim.base import DECELERATE, HOLD

CROSS = str(Path(__file__).parent / "data" / "cross.yaml")  # two 60 nm routes, a 90 deg crossing mid-way
TINY = dict(case=CROSS, aircraft=2, compile=False)  # one aircraft per route, both entering at t = 0


def test_always_hold_meets_at_the_crossing_and_has_no_delay():
    """Both aircraft reach the crossing together: both lose separation (removed), score 0, safe 0 %, LOS 100
    per 100 aircraft; they flew their entry speed all along: delay and work exactly 0."""
    s, raw = evaluate_policy(ConstantPolicy(HOLD), dict(TINY), episodes=2, num_envs=2, seed=0, progress=False)
    assert raw["score"] == [0, 0] and raw["los_aircraft"] == [2, 2] and raw["departed"] == [2, 2]
    assert raw["delay_ds"] == [0, 0] and raw["tas_change_dkt"] == [0, 0]
    assert s["safe_pct"] == 0.0 and s["los_per_100_aircraft"] == 100.0
    assert s["delay_s_per_aircraft"] == 0.0 and s["work_proxy_per_aircraft"] == 0.0
    assert s["speed_changes_per_aircraft"] == 0.0 and s["speed_manoeuvres_per_aircraft"] == 0.0


def _decelerated_delay(env, length_nm: float) -> float:
    """An independent integration (0.01 s Euler) of an aircraft that decelerates from the entry TAS to the
    decelerate target from t = 0 until it is within the goal radius at a decision instant -> its delay (s)."""
    kin, cfg = env.sim.kinematics, env.cfg
    v0 = v = env.dynamics.tas_init
    s = t = 0.0
    steps = 0
    while s < length_nm - cfg.goal_radius_nm:
        for _ in range(1200):  # one 12 s decision step
            v_next = max(v - kin.decel * 0.01, kin.tas_dec)
            s += 0.5 * (v + v_next) * 0.01 / 3600.0
            v = v_next
        steps += 1
    t = steps * cfg.step_s
    return t - s * 3600.0 / v0


def test_always_decelerate_has_the_hand_computed_delay_and_work():
    """on_los=continue: both fly their whole route at the decelerate target; each is late by the independent
    integration's delay (0.1 s units, rounded per aircraft), and its |TAS change| is entry minus target TAS."""
    env = make_env(**TINY, on_los="continue")
    raw = play(env, ConstantPolicy(DECELERATE), 1, progress=False)
    length = float(env.sectors.length[0])
    delay = _decelerated_delay(env, length)
    assert delay > 30.0  # a slower aircraft is late
    assert raw["departed"] == [2] and raw["delay_ds"][0] == pytest.approx(2 * 10 * delay, abs=2)
    kin = env.sim.kinematics
    assert raw["tas_change_dkt"][0] == pytest.approx(2 * 10 * (env.dynamics.tas_init - kin.tas_dec), abs=1)
    s, _ = evaluate_policy(ConstantPolicy(DECELERATE), dict(TINY, on_los="continue"), 1, 1, 0, progress=False)
    assert s["delay_s_per_aircraft"] == pytest.approx(delay, abs=0.1)
    assert s["safe_pct"] == 100.0 * sum(raw["score"]) / 2  # the same episode (env seed of the stream "eval")
    assert s["speed_manoeuvres_per_aircraft"] == 1.0 and s["speed_changes_per_aircraft"] > 1.0


def test_evaluation_json_table_and_episodes_csv_carry_the_metrics(tmp_path, capsys):
    """The CLI's summary has every metric, equal to the episodes.csv sums; the table shows them."""
    rc = main(["policy=random", "aircraft=4", "episodes=4", "num_envs=2", "env.compile=false",
               "env.arrival_min_s=36", "env.arrival_max_s=60", f"out={tmp_path}", "progress=false"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    s = json.loads(cap.out.strip().splitlines()[-1])["scripted"]
    assert set(KEYS) <= set(s)
    rows = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    tot = {k: sum(int(r[k]) for r in rows) for k in ("score", "aircraft", "los_aircraft", "departed", "delay_ds",
                                                      "tas_change_dkt")}
    assert s["safe_pct"] == pytest.approx(100 * tot["score"] / tot["aircraft"], abs=0.01)
    assert s["los_per_100_aircraft"] == pytest.approx(100 * tot["los_aircraft"] / tot["aircraft"], abs=1e-3)
    assert s["delay_s_per_aircraft"] == pytest.approx(tot["delay_ds"] / 10 / tot["departed"], abs=0.01)
    assert s["work_proxy_per_aircraft"] == pytest.approx(tot["tas_change_dkt"] / 10 / tot["aircraft"], abs=0.01)
    for label in ("safe", "LOS / 100 aircraft", "delay", "work proxy"):
        assert f"\n  {label} " in cap.err, label


def test_bluesky_pair_minimum_follows_its_own_steps_not_the_chord():
    """An intruder that flies an arc 3.05 nm round the ownship over the step: the straight line between its
    end points passes 2.64 nm from it (a LOS by the chord), its 1 s track never under 3.04 nm (no LOS)."""
    from atc_torchrl.envs.separation import closest_approach
    from atc_torchrl.sim.bluesky import FAR, BlueSkySim

    ang = np.radians(np.linspace(-30.0, 30.0, 13))
    arc = np.stack([3.05 * np.sin(ang), 3.05 * np.cos(ang)], -1)
    track = [np.stack([np.zeros(2), p]) for p in arc]  # [2 aircraft, 2] at each BlueSky step
    d = BlueSkySim._closest(types.SimpleNamespace(_track_xy=track), [0, 2], 3)
    assert d.shape == (1, 3, 3) and 3.04 < float(d[0, 0, 2]) == float(d[0, 2, 0]) < 3.05
    assert float(d[0, 0, 1]) == float(d[0, 1, 1]) == FAR  # slot 1 not active
    p0, p1 = torch.tensor(track[0], dtype=torch.float32)[None], torch.tensor(track[-1], dtype=torch.float32)[None]
    chord = closest_approach(p0, p1, torch.ones(1, 2))
    assert float(chord[0, 0, 1]) == pytest.approx(3.05 * np.cos(np.radians(30.0)), abs=1e-4)


def test_separation_takes_the_simulators_own_closest_approach():
    """Given the simulator's pairwise minimum (BlueSky's 1 s track), the LOS check uses it, not the chord."""
    from atc_torchrl.envs.physics import separation
    from atc_torchrl.envs.separation import FAR

    cfg = types.SimpleNamespace(los_mode="continuous", los_nm=3.0)
    st = {"pos": torch.tensor([[[0.0, 0.0], [-1.5, 2.6]]]), "los_pairs": torch.zeros(1, 2, 2)}
    p1 = torch.tensor([[[0.0, 0.0], [1.5, 2.6]]])  # the chord passes 2.6 nm from aircraft 0
    active = torch.ones(1, 2, dtype=torch.bool)
    args = (None, cfg, st, None, p1, active, active.float(), 2)
    _, los_chord, _ = separation(*args)
    closest = torch.tensor([[[FAR, 3.05], [3.05, FAR]]])
    d_close, los_track, pairs = separation(*args, closest=closest)
    assert los_chord.all() and not los_track.any() and pairs.sum() == 0
    assert d_close.tolist() == [[pytest.approx(3.05), pytest.approx(3.05)]]
