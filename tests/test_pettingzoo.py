"""The PettingZoo view of the environment (atc_torchrl/interop/pettingzoo_env.py): PettingZoo's own API test,
agents that appear and leave, reproducible resets, the same episodes and scores as our own rollout for a
shipped policy (examples/pettingzoo_play.py), and TorchRL's PettingZooWrapper over it (the training example)."""

import importlib.util
import warnings
from pathlib import Path

import pytest
import torch

pytest.importorskip("pettingzoo")
pytest.importorskip("gymnasium")

from atc_torchrl import make_env  # noqa: E402
from atc_torchrl.evaluation.rollout import ConstantPolicy, play  # noqa: E402
from atc_torchrl.interop.pettingzoo_env import ATCParallelEnv, play_episodes  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "d2mav_a_case_B_seed1.pt"
SMALL = dict(case="B", aircraft=5, arrival_min_s=36.0, arrival_max_s=60.0)  # short episodes (~100 steps)


def example(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_parallel_api_test_passes_without_a_warning():
    from pettingzoo.test import parallel_api_test

    env = ATCParallelEnv(**SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its warnings (an agent given no reward, ...) count as failures too
        parallel_api_test(env, num_cycles=300)


def test_agents_appear_and_leave_and_the_episode_ends_with_its_stats():
    env = ATCParallelEnv(traffic=2, **SMALL)
    space = env.observation_space("aircraft_0")
    assert space["intruders"].shape == (env.env.k, env.env.observation_spec["agents", "intruders"].shape[-1])
    obs, _ = env.reset(seed=1)
    with pytest.raises(ValueError, match="0 decelerate, 1 hold or 2 accelerate"):
        env.step({env.agents[0]: 3})  # refused before anything moves
    seen, gone, rewards, steps = set(env.agents), set(), 0.0, 0
    assert 0 < len(env.agents) < len(env.possible_agents)  # the first wave only: one aircraft per route
    while env.agents:
        assert all(space.contains(obs[a]) for a in env.agents)
        obs, rew, term, trunc, infos = env.step({a: 1 for a in env.agents})
        steps += 1
        assert not (set(env.agents) & gone), "an aircraft came back"
        gone |= {a for a in term if term[a] or trunc[a]}
        seen |= set(env.agents)
        rewards += sum(rew.values())
    stats = infos[next(iter(infos))]["episode"]
    assert seen == gone == set(env.possible_agents) and env.episodes == [stats]
    # the same episode in the env itself: the same statistics and the same summed per-aircraft reward
    ref = make_env(num_envs=1, seed=1, traffic=2, **SMALL)
    td, total = ref.reset(), 0.0
    while True:
        out = ref.step(ConstantPolicy(1)(td))["next"]
        total += float(out["agents", "reward"].sum())
        td = out
        if bool(out["done"]):
            break
    assert {k: int(v) for k, v in out["stats"].items()} == stats
    assert rewards == pytest.approx(total, abs=1e-4)
    assert steps <= stats["steps"]  # (fewer where the sector emptied between arrivals: flown on within a step)


def test_reset_with_a_seed_replays_the_stream_of_make_env():
    """reset(seed=s) restarts the episode stream of make_env(seed=s): the same arrivals, episode after episode."""
    def arrivals(env, seed):
        return [(env.reset(seed=seed if i == 0 else None), env.env.state["arrival"].clone())[1] for i in range(3)]

    view = ATCParallelEnv(**SMALL)
    a, b = arrivals(view, 7), arrivals(view, 7)
    ref = make_env(num_envs=1, seed=7, **SMALL)
    c = []
    for _ in range(3):
        ref.reset()
        c.append(ref.state["arrival"].clone())
    assert all(torch.equal(x, y) and torch.equal(x, z) for x, y, z in zip(a, b, c))
    assert not torch.equal(a[0], a[1])  # the next reset is the stream's next episode


def test_the_play_example_scores_a_shipped_policy_as_our_rollout_does(capsys):
    """Same seed, same episodes: every statistic of every episode (score, LOS, speed changes, delay, TAS
    change) equal to evaluation.rollout.play with LogitsPolicy greedy."""
    result = example("pettingzoo_play").main([str(POLICY), "--episodes", "2", "--aircraft", "3", "--check"])
    assert result["equal"] and result["scores"] == result["rollout_scores"]
    assert "mode=greedy num_envs=1" in result["same_episodes_as"]


def test_torchrl_wrapper_runs_the_view_and_the_training_example_modules():
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    from atc_torchrl.models import make_net

    train = example("pettingzoo_train")
    pz = ATCParallelEnv(pad_reset=True, **{**SMALL, "aircraft": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torchrl's note that it was tested with pettingzoo 1.24.3
        env = PettingZooWrapper(env=pz, use_mask=True, done_on_any=False, categorical_actions=True)
    check_env_specs(env)
    torch.manual_seed(0)
    actor, critic = train.make_modules(make_net("d2mav_a", enc_dim=16, hidden_dim=32))
    with torch.no_grad():  # as the collector does
        batch = env.rollout(400, actor, break_when_any_done=True)
    assert bool(batch[-1]["next", "done"]) and len(pz.episodes) == 1 and batch.shape[0] == pz.episodes[0]["steps"]
    train.add_advantages(batch, critic)
    out = train.make_loss(actor, critic)(batch)
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    assert torch.isfinite(total) and total.requires_grad
