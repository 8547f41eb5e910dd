"""Train D2MAV-A through the PettingZoo view (atc_torchrl.interop) with TorchRL's PettingZooWrapper and its
PPO pieces (Collector, GAE, ClipPPOLoss, ReplayBuffer), the loop of TorchRL's multiagent/mappo_ippo.py: what a user of
another multi-agent library does with this environment. A few iterations show it runs; the scores printed
are the environment's (aircraft that reached their goal without a loss of separation, out of `--aircraft`),
beside always-hold on the same episodes.

    python examples/pettingzoo_train.py                        # 5 iterations from scratch, case A, 10 aircraft
    python examples/pettingzoo_train.py --init policies/d2mav_a_case_A_seed0.pt --iterations 2

The wrapper groups the agents "aircraft_0".."aircraft_{M-1}" as "aircraft" and marks the live ones with
("aircraft", "mask"); agents not in the sector are zero-padded, masked out of the loss and treated as done
(no bootstrapping). Our own trainer (python train.py) does the same with the batched env, much faster.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing too

G = "aircraft"  # the wrapper's group of the agents "aircraft_<k>"


def make_env(args, seed: int):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    from atc_torchrl.interop.pettingzoo_env import ATCParallelEnv

    pz = ATCParallelEnv(case=args.case, aircraft=args.aircraft, seed=seed, pad_reset=True, compile=False)
    # done_on_any=False: the episode ends when every aircraft is done, not at the first departure
    return pz, PettingZooWrapper(env=pz, use_mask=True, done_on_any=False, categorical_actions=True)


def make_modules(net):
    """Actor and critic sharing the network (models/policy.py), on the wrapper's keys."""
    from tensordict.nn import TensorDictModule
    from torch.distributions import Categorical
    from torchrl.modules import ProbabilisticActor

    from atc_torchrl.models.policy import ActiveSlotsNet, SharedValueCritic

    obs = [(G, "observation", k) for k in ("observation", "intruders", "intruder_mask")]
    body = TensorDictModule(ActiveSlotsNet(net), in_keys=[*obs, (G, "mask")],
                            out_keys=[(G, "logits"), (G, "state_value")])
    actor = ProbabilisticActor(body, in_keys={"logits": (G, "logits")}, out_keys=[(G, "action")],
                               distribution_class=Categorical, return_log_prob=True,
                               log_prob_key=(G, "action_log_prob"))
    return actor, SharedValueCritic(body, value_key=(G, "state_value"))


def make_loss(actor, critic):
    from torchrl.objectives import ClipPPOLoss

    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-4, critic_coeff=0.5,
                       loss_critic_type="l2", normalize_advantage=False)
    keys = dict(reward=(G, "reward"), done=(G, "done"), terminated=(G, "terminated"), value=(G, "state_value"),
                advantage=(G, "advantage"), value_target=(G, "value_target"))
    loss.set_keys(action=(G, "action"), sample_log_prob=(G, "action_log_prob"), **keys)
    loss.loss_mask_key = (G, "mask")  # only live aircraft train
    return loss


@torch.no_grad()
def add_advantages(batch, critic, gamma=0.99, lmbda=0.95):
    """GAE over time per aircraft slot, with the slot's own done flags. V(s_t) is the value the actor wrote
    while collecting; V(s_t+1) one pass over "next". (TorchRL's GAE module stacks the batch with its "next",
    whose keys differ here: the functional form is the same estimate.)"""
    from torchrl.objectives.value.functional import generalized_advantage_estimate

    nxt = batch.get("next")
    next_value = critic(nxt.select(*critic.in_keys).clone()).get((G, "state_value"))
    adv, target = generalized_advantage_estimate(
        gamma, lmbda, batch.get((G, "state_value")), next_value, nxt.get((G, "reward")), nxt.get((G, "done")),
        nxt.get((G, "terminated")), time_dim=0)
    valid = batch.get((G, "mask")).unsqueeze(-1)
    adv = (adv - adv[valid].mean()) / adv[valid].std().clamp(min=1e-6)  # normalised over live aircraft only
    batch.set((G, "advantage"), adv)
    batch.set((G, "value_target"), target)


def greedy_scores(net, args, episodes: int) -> tuple[list, list]:
    """Greedy scores of `net` through the PettingZoo view, and always-hold's on the same episodes."""
    from atc_torchrl.interop.pettingzoo_env import ATCParallelEnv, act
    from atc_torchrl.interop.policy import TorchPolicy

    out = []
    for policy in (TorchPolicy(net), lambda own, intr, mask: [1] * len(own)):
        pz = ATCParallelEnv(case=args.case, aircraft=args.aircraft, seed=args.seed + 1, compile=False)
        for _ in range(episodes):
            obs, _ = pz.reset()
            while pz.agents:
                obs = pz.step(act(policy, obs, pz.agents))[0]
        out.append([e["score"] for e in pz.episodes])
    return out[0], out[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", default="A")
    p.add_argument("--aircraft", type=int, default=10)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--frames", type=int, default=1000, help="environment steps per iteration")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=250, help="steps (each with every aircraft slot) per minibatch")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--init", default=None, help="start from a checkpoint or shipped policy file")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement

    from atc_torchrl.models import make_net

    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    if a.init:
        from atc_torchrl.interop.policy import load_network

        net = load_network(a.init)[0].train()
    else:
        net = make_net("d2mav_a")
    pz, env = make_env(a, a.seed)
    actor, critic = make_modules(net)
    loss = make_loss(actor, critic)
    optim = torch.optim.Adam(loss.parameters(), lr=a.lr)
    collector = Collector(env, actor, frames_per_batch=a.frames, total_frames=a.frames * a.iterations)
    buffer = ReplayBuffer(storage=LazyTensorStorage(a.frames), sampler=SamplerWithoutReplacement(),
                          batch_size=a.minibatch)
    seen = 0
    for it, batch in enumerate(collector):
        add_advantages(batch, critic)
        buffer.extend(batch.reshape(-1))
        for _ in range(a.epochs):
            for _ in range(a.frames // a.minibatch):
                out = loss(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        scores = [e["score"] for e in pz.episodes[seen:]]
        seen = len(pz.episodes)
        print(f"iteration {it + 1}: {len(scores)} episodes ended, score "
              f"{statistics.mean(scores) if scores else float('nan'):.2f} / {a.aircraft} (sampled actions)",
              file=sys.stderr)
    collector.shutdown()
    net.eval()
    learned, hold = greedy_scores(net, a, a.eval_episodes)
    result = {"case": a.case, "aircraft": a.aircraft, "iterations": a.iterations, "episodes_trained": seen,
              "greedy_scores": learned, "hold_scores": hold}
    print(f"greedy {statistics.mean(learned):.2f} / {a.aircraft}, always-hold {statistics.mean(hold):.2f} on the same "
          f"{a.eval_episodes} episodes", file=sys.stderr)
    print(result)
    return result


if __name__ == "__main__":
    main()
