"""A learning test that can fail: on a small crossing case, PPO must beat the always-hold policy clearly.

tests/data/cross.yaml: two 60 nm routes crossing at 90 deg at their midpoints; the first aircraft of each
route enter together at t = 0 at (nearly) the same distance from the crossing, so holding speed always loses
that pair; a policy that learns to split their speeds saves it. PPO first falls into "hold everything"
(scores near 0 around iteration 30-50 here) and escapes it by iteration ~70; 120 iterations leave margin.
"""

from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.evaluation.evaluate import evaluate_policy
from atc_torchrl.evaluation.rollout import ConstantPolicy, LogitsPolicy
from atc_torchrl.training.trainer import train
from tests.test_training import ROOT, config

CASE = [
    f"env.case={ROOT / 'tests' / 'data' / 'cross.yaml'}", "env.aircraft=2", "env.arrival_min_s=180",
    "env.arrival_max_s=360", "collector.parallel_episodes=32", "collector.steps=32", "model.enc_dim=32",
    "model.hidden_dim=64", "algo.lr=1e-3", "algo.minibatch_size=512", "algo.epochs=4",
]


def test_ppo_beats_always_hold_on_a_small_crossing(tmp_path):
    cfg = config(*CASE, "train.iterations=120", "train.episodes=null")
    train(cfg, tmp_path)
    policy = LogitsPolicy(network_from_checkpoint(load_checkpoint(tmp_path / "checkpoints" / "last.pt"), "last.pt")[0])
    env_cfg = dict(cfg["env"], compile=False)
    trained, _ = evaluate_policy(policy, env_cfg, episodes=64, num_envs=32, seed=1, progress=False)
    hold, _ = evaluate_policy(ConstantPolicy(1), env_cfg, episodes=64, num_envs=32, seed=1, progress=False)
    assert hold["score_mean"] < 0.5  # the floor: holding loses the first pair almost always
    assert trained["score_mean"] >= hold["score_mean"] + 1.0, (trained["score_mean"], hold["score_mean"])
