"""The TorchRL environment (atc_torchrl.envs.atc_env) against the contract of docs/reference/contracts.md: specs,
reset, bad input, determinism, device, and regressions of bugs found and fixed. Accounting and separation over
random-policy episodes: tests/test_env_episodes.py; intruder selection: tests/test_env_intruders.py. Shared
helpers: tests/env_helpers.py.

Episodes are shrunk for speed: 6 aircraft and 3..5-step inter-arrival gaps (arrival 36..60 s), which also
crowds the routes so that random policies produce losses of separation and shaped rewards.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from atc_torchrl import make_env
from atc_torchrl.envs import features as F
from atc_torchrl.errors import ConfigError
from tests.env_helpers import DEC, SHORT, Recorder, action_td, hold, write_sector


# ---------------------------------------------------------------- 1. specs


@pytest.mark.parametrize(
    "case,num_envs,kw",
    [
        ("A", 2, {}),
        ("B", 3, {}),
        ("C", 2, {}),
        ("D", 3, {}),
        ("B", 2, {"los_mode": "instant_relevant"}),
        ("B", 2, {"on_los": "continue"}),
        ("C", 2, {"performance": "openap"}),
        ("B", 2, {"max_intruders": 2}),  # the closest-K path
    ],
)
def test_check_env_specs(case, num_envs, kw):
    env = make_env(case, num_envs=num_envs, aircraft=5, **SHORT, **kw)
    check_env_specs(env)
    td = env.reset()
    m, k = 5, env.k
    assert td["agents", "observation"].shape == (num_envs, m, F.OWN_FEATURES)
    assert td["agents", "intruders"].shape == (num_envs, m, k, F.INT_FEATURES)
    assert td["agents", "intruder_mask"].shape == (num_envs, m, k) and td["agents", "intruder_mask"].dtype == torch.bool
    assert td["agents", "mask"].shape == (num_envs, m) and td["agents", "mask"].dtype == torch.bool
    assert td["agents", "position"].shape == (num_envs, m, 2)
    out = env.step(td.update(hold(env)))["next"]
    for key in ("reward", "done", "terminated"):
        assert out["agents", key].shape == (num_envs, m, 1)
    for key in ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft"):
        assert out["stats", key].shape == (num_envs,) and out["stats", key].dtype == torch.int64
    for key in ("observation", "intruders", "position", "reward"):
        assert torch.isfinite(out["agents", key]).all()


def test_reset_state_and_observation():
    env = make_env("D", num_envs=3, aircraft=6, **SHORT)
    td = env.reset()
    st = env.state
    assert (st["t"] == 0).all() and not st["left"].any() and not st["los"].any()
    assert torch.equal(st["entered"], st["arrival"] == 0)
    assert torch.equal(td["agents", "mask"], st["entered"])
    for key in ("done", "terminated", "truncated"):
        assert not td[key].any()
    assert not td["agents", "done"].any() and not td["agents", "terminated"].any()
    torch.testing.assert_close(st["v"], torch.full_like(st["v"], env.dynamics.tas_init))
    assert (st["s"] == 0).all()
    for b in range(3):
        sec = env.sectors.sectors[int(st["sector"][b])]
        off = int(env.sectors.route_offset[st["sector"][b]])
        assert int(st["entered"][b].sum()) == sec.num_routes  # one aircraft per route at t = 0
        for j in st["entered"][b].nonzero().squeeze(-1).tolist():
            start = sec.waypoints_xy[int(st["route"][b, j]) - off][0]
            np.testing.assert_allclose(td["agents", "position"][b, j].numpy(), start, atol=1e-4)
    # padding: inactive ownships and empty intruder entries are zeros, never NaN
    inactive = ~td["agents", "mask"]
    assert (td["agents", "observation"][inactive] == 0).all()
    assert (td["agents", "intruders"][~td["agents", "intruder_mask"]] == 0).all()
    assert (td["agents", "position"][inactive] == 0).all()


# ---------------------------------------------------------------- 6. bad input


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"case": "Z"}, "case"),
        ({"aircraft": 0}, "aircraft"),
        ({"aircraft": -3}, "aircraft"),
        ({"aircraft": 2.5}, "aircraft"),
        ({"aircraft": True}, "aircraft"),
        ({"step_s": 0}, "step_s"),
        ({"step_s": -1}, "step_s"),
        ({"step_s": float("nan")}, "step_s"),
        ({"max_intruders": 0}, "max_intruders"),
        ({"bogus_key": 1}, "bogus_key"),
        ({"los_mode": "bogus"}, "los_mode"),
        ({"on_los": "explode"}, "on_los"),
        ({"num_envs": 0}, "num_envs"),
        ({"simulator": "xplane"}, "simulator"),
        ({"arrival_min_s": 400.0}, "arrival_min_s"),
        ({"arrival_min_s": 5.0, "arrival_max_s": 5.0}, "arrival_min_s"),
        ({"reward": {"psi": -1.0}}, "reward.psi"),
        ({"reward": {"gamma": 1.0}}, "gamma"),
        ({"selection": {"radius_nm": -1.0}}, "selection.radius_nm"),
        ({"selection": {"nearest": 3}}, "nearest"),
        ({"dynamics": {"accel_ms2": 0.0}}, "accel_ms2"),
        ({"dynamics": {"thrust": 1.0}}, "thrust"),
    ],
)
def test_bad_input_raises_config_error_naming_the_field(kwargs, field):
    kw = {"case": "B", "num_envs": 1, "aircraft": 3, **kwargs}
    with pytest.raises(ConfigError) as err:
        make_env(**kw)
    assert field in str(err.value)


def test_unknown_performance_model_raises_config_error():
    with pytest.raises(ConfigError, match="bogus"):
        make_env("B", aircraft=3, performance="bogus")


def test_unknown_performance_model_message_names_field():
    with pytest.raises(ConfigError, match="performance"):
        make_env("B", aircraft=3, performance="bogus")


@pytest.mark.parametrize(
    "routes,field",
    [
        ([[[40.0, -90.0]], [[39.5, -90.0], [40.5, -90.0]]], "routes[0].waypoints"),
        ([[[40.0, -90.6], [40.0, -89.4]], [[39.5, -90.0], [95.0, -90.0]]], "routes[1].waypoints[1]"),
    ],
)
def test_bad_sector_file(tmp_path, routes, field):
    path = write_sector(tmp_path, routes)
    with pytest.raises(ConfigError) as err:
        make_env(path, aircraft=3)
    assert field in str(err.value) and "sector.yaml" in str(err.value)
    if "95" in str(routes):
        assert "latitude" in str(err.value)


def test_missing_sector_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        make_env(str(tmp_path / "nope.yaml"), aircraft=3)


# ---------------------------------------------------------------- 7. determinism


def test_same_seed_same_rollout_different_seed_different_arrivals():
    def run(seed):
        env = make_env("B", num_envs=2, aircraft=4, seed=seed, **SHORT)
        torch.manual_seed(123)
        return env, env.rollout(150, break_when_any_done=False)

    env1, td1 = run(7)
    _, td2 = run(7)
    assert td1["next", "done"].any(), "the rollout should include a partial reset"
    assert (td1 == td2).all()
    env3 = make_env("B", num_envs=2, aircraft=4, seed=8, **SHORT)
    env1.set_seed(7)
    env1.reset()
    env3.set_seed(8)
    env3.reset()
    assert not torch.equal(env1.state["arrival"], env3.state["arrival"])
    # re-seeding reproduces the episode
    arrivals = env1.state["arrival"].clone()
    env1.set_seed(7)
    env1.reset()
    assert torch.equal(env1.state["arrival"], arrivals)


# ---------------------------------------------------------------- 8. device


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_rollout_matches_cpu(dev="cuda"):  # dev="cpu": a dry run of the logic without a GPU
    kw = dict(num_envs=2, aircraft=6, seed=0, **SHORT)
    cpu, gpu = make_env("C", **kw), make_env("C", device=dev, **kw)
    td_c = cpu.reset()
    gpu.reset()
    gpu.state = cpu.state.clone().to(dev)  # the two devices' generators differ: fly the same traffic
    td_g = gpu._observe(gpu.state["left"].unsqueeze(-1), torch.zeros(2, 1, dtype=torch.bool, device=dev), count_overflow=False)
    g = torch.Generator().manual_seed(0)
    for _ in range(40):
        a = torch.randint(0, 3, (2, 6), generator=g)
        out_c = cpu.step(td_c.update(action_td(cpu, a)))
        out_g = gpu.step(td_g.update(action_td(gpu, a)))
        for key in (("agents", "observation"), ("agents", "intruders"), ("agents", "position"), ("agents", "reward")):
            torch.testing.assert_close(out_g[("next",) + key].cpu(), out_c[("next",) + key], atol=1e-3, rtol=1e-4)
        for key in (("agents", "mask"), ("agents", "intruder_mask"), ("agents", "done"), ("done",)):
            assert torch.equal(out_g[("next",) + key].cpu(), out_c[("next",) + key])
        td_c, td_g = (step_mdp(o, reward_keys=cpu.reward_keys, done_keys=cpu.done_keys, action_keys=cpu.action_keys)
                      for o in (out_c.clone(), out_g.clone()))
    assert td_c["agents", "mask"].any()
    # the CUDA generator draws its own traffic (it differs from the CPU one), by the same rules
    gpu.reset()
    arrival, route = gpu.state["arrival"].cpu(), gpu.state["route"].cpu()
    assert (arrival.diff(dim=-1) >= 0).all() and ((arrival == 0).sum(-1) == 3).all()
    assert ((route >= 0) & (route < 3)).all()


# ---------------------------------------------------------------- regressions of bugs found and fixed


def test_instant_relevant_counts_every_los_pair():
    env = make_env("B", num_envs=1, aircraft=3, los_mode="instant_relevant",
                   selection={"same_route_max": 1, "radius_nm": 0.0})
    env.reset()
    st = env.state
    # one route: slot 1 is 2 nm behind slot 0 (its nearest), slot 2 is 1 nm ahead of slot 0 (slot 0's nearest)
    st["route"], st["s"] = torch.zeros(1, 3, dtype=torch.long), torch.tensor([[20.0, 18.0, 21.0]])
    st["entered"], st["arrival"] = torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 3, dtype=torch.long)
    st["pos"] = env.sectors.locate(st["route"], st["s"])
    out = env.step(hold(env))["next"]
    assert env.state["los"].all()  # every aircraft has its selected intruder within 3 nm
    assert int(out["stats", "los_pairs"]) == 2  # pairs (0, 1) and (0, 2); got 1


def test_truncation_ends_every_slot():
    env = make_env("B", num_envs=1, aircraft=6, **SHORT)
    env.reset()
    env.max_steps = 3
    for _ in range(3):
        out = env.step(hold(env))["next"]
    assert out["truncated"].all() and out["done"].all() and not out["terminated"].any()
    flying = out["agents", "mask"][0]
    assert flying.any()
    assert out["agents", "done"][0, flying].all()
    assert not out["agents", "terminated"][0, flying].any()


def test_overflow_counts_the_reset_observation():
    env = make_env("C", num_envs=1, aircraft=3, max_intruders=1)  # three routes, all crossing: 2 qualify each
    td = env.reset()
    assert td["agents", "intruder_mask"].sum(-1).tolist() == [[1, 1, 1]]
    out = env.step(td.update(hold(env)))["next"]
    # 3 dropped pairs in the reset observation + 3 in the first step's
    assert int(out["stats", "intruder_overflow"]) == 6


def test_initial_speed_within_commanded_range():
    """A slow initial speed is valid when "decelerate" commands a slower one: the aircraft start at it, and
    decelerating brings them down to the commanded floor and no further."""
    env = make_env("B", aircraft=3, dynamics={"cas_min_kt": 100.0, "cas_decel_target_kt": 110.0, "cas_init_kt": 120.0})
    dyn = env.dynamics
    assert dyn.cas(dyn.tas_min) == pytest.approx(110.0, abs=1e-6) and dyn.tas_min < dyn.tas_init < dyn.tas_max
    env.reset()
    assert env.active.all()  # case B's three routes: one aircraft each at t = 0
    torch.testing.assert_close(env.state["v"], torch.full_like(env.state["v"], dyn.tas_init))
    lowest = env.state["v"].clone()
    dec = action_td(env, torch.full((1, 3), DEC, dtype=torch.long))
    for _ in range(3):  # (tas_init - tas_min) / (0.972 kt/s * 12 s) < 2 steps
        env.step(dec)
        assert (env.state["v"] >= dyn.tas_min - 1e-3).all() and (env.state["v"] <= lowest).all()
        lowest = env.state["v"].clone()
    torch.testing.assert_close(env.state["v"], torch.full_like(env.state["v"], dyn.tas_min))


def test_initial_speed_below_commanded_range_is_a_config_error():
    """cas_init_kt under the "decelerate" target (156 kt) cannot be flown: one ConfigError naming the field."""
    with pytest.raises(ConfigError, match=r"cas_init_kt = 120") as err:
        make_env("B", aircraft=3, dynamics={"cas_min_kt": 100.0, "cas_init_kt": 120.0})
    assert "156" in str(err.value), err.value  # the reachable range it names starts at the decelerate target


def test_step_output_does_not_alias_the_state():
    env = make_env("B", num_envs=2, aircraft=4, **SHORT)
    rec = Recorder(env)
    torch.manual_seed(0)
    td = env.rollout(120, break_when_any_done=False)
    _, after = rec.stacked()
    assert after["left"].any(-1).any(-1).all()
    assert torch.equal(td["next", "agents", "done"].squeeze(-1), after["left"])


def test_step_and_maybe_reset_keeps_final_agent_done():
    env = make_env("B", num_envs=2, aircraft=4, **SHORT)
    g = torch.Generator().manual_seed(0)
    td, finished = env.reset(), 0
    for _ in range(150):
        td.update(action_td(env, torch.randint(0, 3, (2, 4), generator=g)))
        full, td = env.step_and_maybe_reset(td)
        done = full["next", "done"].squeeze(-1)
        if done.any():
            finished += 1
            assert full["next", "agents", "done"][done].all(), "every slot of a finished episode is done"
    assert finished


def test_observe_is_the_current_observation_without_side_effects():
    env = make_env("C", num_envs=2, aircraft=6, seed=3, compile=False, **SHORT)
    td = env.reset()
    for _ in range(20):
        td = env.step(td.update(hold(env)))["next"]
    overflow = env.state["intruder_overflow"].clone()
    obs = env.observe()
    for key in ("observation", "intruders", "intruder_mask", "mask", "position"):
        assert torch.equal(obs["agents", key], td["agents", key]), key
    assert torch.equal(env.state["intruder_overflow"], overflow)  # nothing counted twice


def test_freed_memory_is_kept_in_the_heap_only_for_large_batches(monkeypatch):
    """The heap setting is per process and costs a training process its memory (the update fragments the
    kept heap: an LSTM run grew to 13.5 GB): a 30-episode batch leaves glibc's defaults alone."""
    import atc_torchrl.envs.atc_env as atc_env

    calls = []
    monkeypatch.setattr(atc_env, "retain_freed_memory", lambda: calls.append(True))
    atc_env.make_env("A", num_envs=30, aircraft=4, compile=True)
    assert not calls
    atc_env.make_env("A", num_envs=atc_env.RETAIN_MIN_ENVS, aircraft=4, compile=True)
    assert calls == [True]
