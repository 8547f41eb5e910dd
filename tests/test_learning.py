"""A learning test that can fail: on a small crossing case, PPO must beat always-hold and random clearly.

tests/data/cross.yaml: two 60 nm routes crossing at 90 deg at their midpoints; the first aircraft of each
route enter together at t = 0 at (nearly) the same distance from the crossing, so holding speed always loses
that pair (score 0 of 2); a policy that splits their speeds saves it (score 2).

Floors that make each score mean it: always-hold < 0.5 (it loses the pair), uniform random < 1.0 (it splits
the pair now and then), the policy PPO trained (25 iterations, seed 0, sampled from its logits: the policy PPO
optimises and plays) >= 1.5 and >= random + 1.0. entropy_coef 0.03 keeps PPO out of "hold everything", where a
small entropy bonus can leave it. 8 epochs per batch: seeds 0-7 each scored 2.0 after 25 iterations (1.78-2.0
after 20), where 4 epochs left seed 1 at 0.66 after 40; 25 iterations of 8 epochs train in ~30 % less time than
40 of 4. The greedy (argmax) policy is not scored: both aircraft of the symmetric pair may get the same argmax, so
the learnt split is in the sampling.
"""

from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint
from atc_torchrl.evaluation.evaluate import evaluate_policy
from atc_torchrl.evaluation.rollout import ConstantPolicy, LogitsPolicy
from atc_torchrl.models import RandomPolicy
from atc_torchrl.training.trainer import train
from tests.test_training import ROOT, config

CASE = [
    f"env.case={ROOT / 'tests' / 'data' / 'cross.yaml'}", "env.aircraft=2", "env.arrival_min_s=180",
    "env.arrival_max_s=360", "collector.parallel_episodes=32", "collector.steps=32", "model.enc_dim=32",
    "model.hidden_dim=64", "algo.lr=1e-3", "algo.minibatch_size=512", "algo.epochs=8", "algo.entropy_coef=0.03",
]


def test_ppo_beats_always_hold_and_random_on_a_small_crossing(tmp_path):
    cfg = config(*CASE, "train.iterations=25", "train.episodes=null")
    train(cfg, tmp_path)
    net = network_from_checkpoint(load_checkpoint(tmp_path / "checkpoints" / "last.pt"), "last.pt")[0]
    env_cfg = dict(cfg["env"], compile=False)

    def score(policy):
        return evaluate_policy(policy, env_cfg, episodes=64, num_envs=32, seed=1, progress=False)[0]["score_mean"]

    trained = score(LogitsPolicy(net, greedy=False, seed=0))
    hold, random = score(ConstantPolicy(1)), score(RandomPolicy(seed=0))
    assert hold < 0.5, hold  # the floor: holding loses the first pair almost always
    assert random < 1.0, random  # random advisories split the pair now and then
    assert trained >= 1.5, (trained, random, hold)  # the trained policy saves it in most episodes
    assert trained >= random + 1.0 and trained >= hold + 1.0, (trained, random, hold)
