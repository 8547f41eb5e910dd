"""The BlueSky backend (env.simulator = bluesky) and the fast backend checked against it.

Parity: the same sector, arrivals and action sequence flown by both backends over whole episodes, every case
and each performance model at least twice (8 aircraft arriving every 3..5 steps, 12 on case C, which crowds
the routes: losses of separation in every one). Stated tolerances: positions within 0.1 nm and speeds within
0.2 kt at every decision step (the goal was under 1 nm), the same LOS pairs (by callsign), and BlueSky's own
conflict detection (3 nm zone) seeing the same pairs.

BlueSky initialises once per process (sim/bluesky.py); pytest-xdist's --dist loadfile keeps this module in one.

CI installs BlueSky and sets ATC_REQUIRE_BLUESKY=1, so a missing BlueSky fails there instead of skipping.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

try:
    import bluesky  # noqa: F401
except ImportError:
    if os.environ.get("ATC_REQUIRE_BLUESKY") == "1":
        raise
    pytest.skip('BlueSky not installed (pip install -e ".[bluesky]")', allow_module_level=True)

from torchrl.envs.utils import check_env_specs

from atc_torchrl import make_env
from atc_torchrl.envs.separation import FAR, closest_approach
from atc_torchrl.errors import ConfigError
from atc_torchrl.sim import bluesky as bsmod
from atc_torchrl.errors import SimulatorError
from atc_torchrl.evaluation.evaluate import evaluate_policy
from atc_torchrl.models.baselines import ConstantPolicy
from atc_torchrl.sim.base import DECELERATE, HOLD

POS_TOL_NM, SPEED_TOL_KT = 0.1, 0.2


def actions(env, generator):
    """Random advisories, 70% hold: speed changes in every direction, as a learning policy makes them."""
    m = env.m
    a = torch.randint(0, 3, (1, m), generator=generator)
    a = torch.where(torch.rand(1, m, generator=generator) < 0.7, torch.ones_like(a), a)
    return TensorDict({"agents": TensorDict({"action": a}, [1, m])}, [1])


def pair_set(env, los_pairs=None) -> set[frozenset]:
    """An episode's LOS pairs (the env's [M, M] i < j slot marks; default its state's) as callsign pairs, the
    form of BlueSkySim.referee_pairs."""
    los_pairs = env.state["los_pairs"][0] if los_pairs is None else los_pairs
    acids = env.sim.commands.acids
    return {frozenset((acids[i], acids[j])) for i, j in (los_pairs > 0).nonzero().tolist()}


def fly_both(case, performance, aircraft=30, seed=3, **env_kw):
    """Step both backends with the same advisories until both episodes end; the largest differences."""
    kw = dict(aircraft=aircraft, seed=seed, on_los="continue", performance=performance, **env_kw)
    envs = make_env(case, simulator="vector", **kw), make_env(case, simulator="bluesky", **kw)
    outs = [env.reset() for env in envs]
    g = torch.Generator().manual_seed(seed)
    pos_err = speed_err = 0.0
    m = envs[0].m
    closest = torch.full((m, m), FAR)  # each pair's closest approach over the episode, fast backend
    while not all(bool(o["done"]) for o in outs):
        act = actions(envs[0], g)
        p0, a0 = envs[0].state["pos"].clone(), envs[0].active.float()
        outs = [o if bool(o["done"]) else env.step(act.clone())["next"] for env, o in zip(envs, outs)]
        vec, blue = (env.state for env in envs)
        closest = torch.minimum(closest, closest_approach(p0, vec["pos"], a0)[0])
        both = envs[0].active & envs[1].active
        # An aircraft may reach its goal (5 nm from the route end) one step earlier in one backend, when the
        # two positions straddle that circle; nothing else may differ.
        odd = envs[0].active ^ envs[1].active
        if odd.any():
            st = vec if bool((envs[0].active & odd).any()) else blue
            to_goal = envs[0].sectors.length[st["route"]] - envs[0].cfg.goal_radius_nm - st["s"]
            assert float(to_goal[odd].abs().max()) < POS_TOL_NM + 1e-3, "an aircraft entered or left in one backend only"
        if both.any():
            pos_err = max(pos_err, float((vec["pos"] - blue["pos"]).norm(dim=-1)[both].max()))
            speed_err = max(speed_err, float((vec["v"] - blue["v"]).abs()[both].max()))
    return envs, outs, pos_err, speed_err, closest


SMALL = dict(aircraft=8, arrival_min_s=36.0, arrival_max_s=60.0)  # 8 aircraft, 3..5-step gaps: ~100-240 steps


# The cost is BlueSky's 1 s steps, ~100 decision steps per B episode and ~230 per A or C episode, so B flies
# both models and A and C one each.
@pytest.mark.parametrize(
    "case,performance,size",
    [("A", "openap", SMALL), ("B", "legacy", SMALL), ("B", "openap", SMALL), ("C", "legacy", dict(SMALL, aircraft=12))],
    ids=["A-openap-8", "B-legacy-8", "B-openap-8", "C-legacy-12"],
)
def test_parity_whole_episode(case, performance, size):
    (vec, blue), (out_v, out_b), pos_err, speed_err, closest = fly_both(case, performance, **size)
    # A pair whose closest approach lies within the position tolerance of the minimum may be a LOS in one
    # backend only; every other pair must agree.
    los = vec.cfg.los_nm
    borderline_mask = ((closest - los).abs() < POS_TOL_NM).triu(1)
    borderline = pair_set(vec, borderline_mask.float())
    fast, backend, referee = pair_set(vec), pair_set(blue), set(blue.sim.referee_pairs)
    n_los, n_ref = int(out_b["stats", "los_pairs"]), int(out_b["stats", "bluesky_los_pairs"])
    print(f"case {case} {performance} {size['aircraft']} aircraft: max position error {pos_err:.4f} nm, max speed "
          f"error {speed_err:.4f} kt, LOS pairs {len(fast)} fast / {n_los} bluesky backend / {n_ref} BlueSky CD, "
          f"{len(borderline)} borderline")
    assert pos_err < POS_TOL_NM
    assert speed_err < SPEED_TOL_KT
    assert len(fast) > 0  # the random advisories do make losses of separation to compare
    assert int(out_v["stats", "los_pairs"]) == len(fast) and n_los == len(backend) and n_ref == len(referee)
    assert (fast ^ backend) <= borderline, (sorted(map(sorted, fast ^ backend)), sorted(map(sorted, borderline)))
    assert abs(int(out_v["stats", "steps"]) - int(out_b["stats", "steps"])) <= 1
    # BlueSky's own conflict detection (1 s checks, 3 nm zone) referees the same pairs
    assert (referee ^ backend) <= borderline, (sorted(map(sorted, referee ^ backend)), sorted(map(sorted, borderline)))
    assert blue.sim.bs.traf.ntraf == 0  # every aircraft left: deleted in BlueSky too


def test_specs_and_reset_without_leaks():
    env = make_env("C", simulator="bluesky", aircraft=8, seed=5)
    check_env_specs(env)
    env.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(40):
        env.step(actions(env, g))
    assert env.sim.bs.traf.ntraf == int(env.active.sum()) > 0
    sim_before = env.sim.bs.sim
    env.reset()  # a new episode: BlueSky keeps running (no re-init), only the traffic is replaced
    assert env.sim.bs.sim is sim_before
    assert env.episodes_started >= 2
    entered = [env.sim.commands.acids[k] for k in env.state["entered"][0].nonzero().squeeze(-1).tolist()]
    assert sorted(env.sim.aircraft) == sorted(entered)
    assert env.sim.referee_pairs == set() and env.sim.t == 0.0


def test_bad_input_errors():
    with pytest.raises(ConfigError, match="one episode per process"):
        make_env("A", simulator="bluesky", num_envs=2)
    with pytest.raises(ConfigError, match="BlueSky's legacy model"):
        make_env("A", simulator="bluesky", dynamics={"accel_ms2": 0.3})
    with pytest.raises(ConfigError, match="simulator"):
        make_env("A", simulator="xplane")
    with pytest.raises(ConfigError, match="dt_s"):
        make_env("A", simulator="bluesky", bluesky={"dt_s": 5.0})


def test_not_installed_names_the_extra(monkeypatch):
    monkeypatch.setitem(bsmod._STATE, "bs", None)
    monkeypatch.setitem(sys.modules, "bluesky", None)  # import bluesky now raises ImportError
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[bluesky\]"'):
        make_env("A", simulator="bluesky")


def test_failure_names_episode_and_seed():
    env = make_env("B", simulator="bluesky", aircraft=6, seed=11)
    env.reset()
    env.sim.bs.traf.delete(0)  # BlueSky loses an aircraft behind the env's back
    with pytest.raises(SimulatorError, match=r"bluesky simulator failed in episode 0 \(env seed 11, case B.*no longer in BlueSky"):
        env.step(actions(env, torch.Generator()))


def test_one_simulator_per_process():
    first = make_env("A", simulator="bluesky", aircraft=4, seed=1)
    first.reset()
    second = make_env("A", simulator="bluesky", aircraft=4, seed=2)
    second.reset()  # takes BlueSky over
    with pytest.raises(SimulatorError, match="one simulator per"):
        first.step(actions(first, torch.Generator()))


class RandomAdvisories:
    """A seeded random policy (70% hold), as a torchrl-style callable on the env's TensorDict."""

    def __init__(self, seed):
        self.g = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        m = td["agents", "mask"].shape[-1]
        a = torch.randint(0, 3, (1, m), generator=self.g)
        td.set(("agents", "action"), torch.where(torch.rand(1, m, generator=self.g) < 0.7, torch.ones_like(a), a))
        return td


def replay(path, seconds):
    """Load a .scn with BlueSky's own IC command and fly it; the simulator afterwards."""
    sim = bsmod.BlueSkySim(performance="legacy")
    sim.clear()
    sim.run([f"IC {path}"], record=False)
    sim.fly(seconds)
    return sim


def test_exported_scenario_replays_in_bluesky(tmp_path):
    from atc_torchrl.evaluation.scenario_export import export_episode

    kw = dict(aircraft=10, seed=4, on_los="continue", arrival_min_s=36.0, arrival_max_s=60.0)  # ~100 steps
    fast_env = make_env("B", **kw)
    path, stats = export_episode(fast_env, RandomAdvisories(0), tmp_path / "fast.scn", "fast backend")
    text = open(path).read()
    assert text.count(" CRE AC") == 0 and text.count(">CRE AC") == 10 and text.count(">DEL AC") == 10
    assert ">IMPL PERFBASE LEGACY" in text and ">ZONER 3" in text
    times = [line.split(">")[0] for line in text.splitlines() if not line.startswith("#")]
    assert times == sorted(times) and times[0] == "00:00:00.00"
    assert stats["los_pairs"] > 0
    # BlueSky replays the fast backend's episode: every aircraft flies its route and is deleted, and its
    # conflict detection sees the LOS pairs the fast backend counted.
    sim = replay(path, (stats["steps"] + 1) * 12.0)
    assert sim.bs.traf.ntraf == 0
    fast_pairs = pair_set(fast_env)
    assert len(fast_pairs) == stats["los_pairs"] and sim.referee_pairs == fast_pairs
    # The BlueSky backend's own log of the same episode holds the same commands (hold CAS up to rounding).
    blue_env = make_env("B", simulator="bluesky", **kw)
    path_b, stats_b = export_episode(blue_env, RandomAdvisories(0), tmp_path / "blue.scn")
    fast = [line for line in text.splitlines() if not line.startswith("#")]
    blue = [line for line in open(path_b).read().splitlines() if not line.startswith("#")]
    assert len(fast) == len(blue)
    for f, b in zip(fast, blue):
        if ">SPD" in f:
            assert f.rsplit(" ", 1)[0] == b.rsplit(" ", 1)[0]
            assert abs(float(f.rsplit(" ", 1)[1]) - float(b.rsplit(" ", 1)[1])) < 0.1
        else:
            assert f == b
    assert stats_b["los_pairs"] == stats["los_pairs"] and stats_b["score"] == stats["score"]
    assert pair_set(blue_env) == blue_env.sim.referee_pairs == fast_pairs


def test_referee_agrees_when_aircraft_are_removed_on_los():
    """on_los=remove deletes an aircraft at the end of the step it lost separation in: BlueSky's CD must
    still see that step's final positions (it runs before each move), so it names the same pairs and the same
    aircraft as the project's count. A crowded case B episode (12 aircraft, 3..5-step gaps), random advisories."""
    from atc_torchrl.models import RandomPolicy

    env = make_env("B", simulator="bluesky", aircraft=12, seed=7, arrival_min_s=36.0, arrival_max_s=60.0)
    policy = RandomPolicy(seed=1)
    td = env.reset()
    while not bool(td["done"]):
        td = env.step(policy(td))["next"]
    pairs, referee = pair_set(env), set(env.sim.referee_pairs)
    acids = env.sim.commands.acids
    in_los = {acids[k] for k in env.state["los"][0].nonzero().squeeze(-1).tolist()}
    assert len(pairs) >= 4, pairs
    assert referee == pairs, (sorted(map(sorted, referee ^ pairs)))
    assert set().union(*referee) == in_los
    assert int(td["stats", "los_pairs"]) == int(td["stats", "bluesky_los_pairs"]) == len(pairs)
    assert int(td["stats", "bluesky_los_aircraft"]) == int(td["stats", "los_aircraft"]) == len(in_los)
    assert env.sim.bs.traf.ntraf == 0


def sabotaged_env():
    """A worker's env in which BlueSky loses an aircraft at step 5 (module level: spawned workers import it)."""
    env = make_env("B", simulator="bluesky", aircraft=6, seed=11)
    update = env.sim.update

    def lose_one(state, left_now, entering):
        update(state, left_now, entering)
        if int(state["t"][0]) == 5:
            env.sim.bs.traf.delete(0)

    env.sim.update = lose_one
    return env


def test_worker_failure_is_one_clear_error(tmp_path, monkeypatch):
    from torchrl.collectors import MultiSyncCollector

    from atc_torchrl.errors import WorkerFailure
    from atc_torchrl.evaluation.rollout import ConstantPolicy
    from atc_torchrl.training.collect import batches

    failure = tmp_path / "worker_failure.txt"
    monkeypatch.setenv(WorkerFailure.FILE_VAR, str(failure))
    collector = MultiSyncCollector([sabotaged_env], ConstantPolicy(1), frames_per_batch=20, total_frames=-1)
    try:
        with pytest.raises(WorkerFailure, match=r"episode 0 \(env seed 11, case B.*no longer in BlueSky"):
            for _ in batches(collector, failure):
                pass
    finally:
        collector.shutdown()


def test_calibration_matches_the_fast_backend(capsys, monkeypatch):
    """scripts/calibrate_bluesky.py: BlueSky's measured rates, envelope and initial speed agree with the fast
    backend's configuration (exit code 0 only if every figure is within tolerance). OpenAP, whose rates are a
    profile over speed, is measured; the legacy model's constant rates are held by the parity tests' speeds."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scripts"))
    try:
        import calibrate_bluesky
    finally:
        sys.path.pop(0)
    measured, measure = {}, calibrate_bluesky.measure  # each model flown once; the second check reuses it

    def measure_once(model):
        if model not in measured:
            measured[model] = measure(model)
        return measured[model]

    monkeypatch.setattr(calibrate_bluesky, "measure", measure_once)
    assert calibrate_bluesky.main(["--models", "openap"]) == 0
    table = capsys.readouterr().out
    assert table.count("| ok |") == 7 and "OFF" not in table
    # The old guess for OpenAP (a constant 0.55 m/s^2 deceleration) is caught.
    from dataclasses import replace

    from atc_torchrl.sim.dynamics import make_dynamics

    old = replace(make_dynamics("openap"), rate_profile=(), decel_ms2=0.55)
    monkeypatch.setattr(calibrate_bluesky, "make_dynamics", lambda model: old)
    assert calibrate_bluesky.main(["--models", "openap"]) == 1
    assert "| openap | deceleration rate, mean over the sweep | 0.526 | 0.550 | m/s^2 | OFF |" in capsys.readouterr().out


def test_training_in_bluesky(tmp_path):
    """train() with env.backend=bluesky, in-process (one episode stream), then its refereed evaluation; BlueSky at
    the authors' 12 s step (the 1 s step is the parity tests')."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atc_torchrl.training.trainer import train

    conf = os.path.join(os.path.dirname(__file__), "..", "conf")
    base = ["env.simulator=bluesky", "env.case=B", "env.aircraft=4", "env.arrival_min_s=36", "env.arrival_max_s=60",
            "env.bluesky.dt_s=12", "model.enc_dim=16", "model.hidden_dim=32", "collector.steps=60",
            "train.iterations=3", "train.episodes=null", "train.eval_episodes=1", "checkpoint.select_episodes=0",
            "logger.wandb.enabled=false", "threads=1"]
    with initialize_config_dir(config_dir=os.path.abspath(conf), version_base="1.3"):
        bad = OmegaConf.to_container(compose("config", overrides=base + ["collector.parallel_episodes=4"]))
        good = OmegaConf.to_container(compose("config", overrides=base + ["collector.parallel_episodes=1"]))
    with pytest.raises(ConfigError, match="one episode per process.*collector.workers=4"):
        train(bad, tmp_path / "bad")
    result = train(good, tmp_path / "run")
    assert result["iterations"] == 3 and result["episodes"] >= 1
    for mode in ("greedy", "sampled"):
        ev = result["eval"][mode]
        assert ev["simulator"] == "bluesky" and "bluesky_cd_los_pairs_per_episode" in ev, mode
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()


def test_a_stopped_bluesky_evaluation_resumes_with_the_same_episodes(tmp_path, monkeypatch):
    """BlueSky flies one episode at a time: stopped after its first episode of two, the evaluation goes on in a
    new BlueSky env and gives the episodes, actions and BlueSky referee counts of a run never stopped."""
    from atc_torchrl.evaluation import partial as partial_mod
    from atc_torchrl.evaluation.evaluate import evaluate_policy
    from atc_torchrl.models import RandomPolicy

    cfg = dict(case="B", simulator="bluesky", aircraft=4, arrival_min_s=36.0, arrival_max_s=60.0,
               bluesky={"dt_s": 12.0})

    def run(path):
        return evaluate_policy(RandomPolicy(seed=5), cfg, episodes=2, num_envs=1, seed=2, progress=False,
                               resume=(path, {"policy": "random"}))[1]

    full = run(tmp_path / "full.pt")
    save = partial_mod.PartialEvaluation.save

    def stop_after_one(self, stats, *args):
        save(self, stats, *args)
        if len(stats["score"]) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", stop_after_one)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "stopped.pt")
    monkeypatch.setattr(partial_mod.PartialEvaluation, "save", save)
    resumed = run(tmp_path / "stopped.pt")
    for k in ("score", "los_pairs", "speed_changes", "steps", "bluesky_los_pairs", "actions", "agent_steps"):
        assert resumed[k] == full[k], k


# ----- BlueSky's own speed changes (MVP's), counted as the env counts advisories (tests/test_metrics.py: the rest)
CROSS_TWO = dict(case=str(Path(__file__).parent / "data" / "cross.yaml"), aircraft=2, compile=False)


def test_bluesky_counts_commanded_speed_changes_as_the_env_counts_advisories():
    """Resolution off: decelerate, hold, decelerate for aircraft 0 is 2 speed changes and 2 manoeuvres in
    BlueSky's commanded speeds as in the env's advisories; aircraft 1 holds (none)."""
    env = make_env(**CROSS_TWO, simulator="bluesky")
    env.reset()
    for a0 in (DECELERATE, HOLD, DECELERATE):
        td = env.step(TensorDict({"agents": TensorDict({"action": torch.tensor([[a0, HOLD]])}, [1, 2])}, [1]))
    stats = td.get(("next", "stats"))
    assert int(stats["speed_changes"]) == 2
    assert int(stats["bluesky_speed_changes"]) == 2 and int(stats["bluesky_speed_manoeuvres"]) == 2
    assert int(stats["tas_change_dkt"]) > 0


def test_mvp_speed_changes_are_read_off_bluesky():
    """policy=mvp's advisories are all hold; its speed changes are BlueSky's (MVP resolves the crossing by
    speed), reported in the same keys, with manoeuvres no more than changes."""
    cfg = dict(CROSS_TWO, simulator="bluesky", bluesky={"resolution": "mvp_speed"})
    s, raw = evaluate_policy(ConstantPolicy(HOLD), cfg, episodes=1, num_envs=1, seed=0, progress=False)
    assert raw["speed_changes"] == [0] and raw["bluesky_speed_changes"][0] > 0
    assert s["speed_changes_from"] == "bluesky commanded speeds"
    assert s["speed_changes_per_aircraft"] == raw["bluesky_speed_changes"][0] / 2
    assert 0 < s["speed_manoeuvres_per_aircraft"] <= s["speed_changes_per_aircraft"]
    assert s["speed_manoeuvres_per_aircraft"] == raw["bluesky_speed_manoeuvres"][0] / 2
