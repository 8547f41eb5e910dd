"""Imitation of the oracle (issue 28): the network starts from the centralised planner's advisories, learned by
behaviour cloning and DAgger (Ross et al., 2011), before PPO trains it on its own reward.

    python train.py +case=generalist algo.imitation_episodes=400 algo.imitation_rounds=2

Round 1 plays `imitation_episodes` episodes of the training env flown by the oracle (oracle/policy.py: it plans
each episode from its arrivals and flies the plan) and records, for every active aircraft and step, the
observation the policy would see and the oracle's advisory. Each further round lets the network (sampling) fly
the same number of fresh episodes while the oracle labels them: where an aircraft is off the oracle's flight,
the label is the oracle's tracker back to its plan, so the network learns what to do in the states it reaches
itself. After each round the actor is fitted to all the labels so far (cross-entropy) and the critic to the
discounted returns of the episodes (their reward is the env's own), so that PPO starts with a value that matches
its policy. The weights are saved in <run>/checkpoints/imitation.pt and PPO goes on from them (given an
init_from, imitation starts from those weights); a resumed run skips all of it.

Why our own loop and not the collector: the oracle plans from the environment's state (every arrival of the
episode), which a collector's worker processes do not hand out; one batched env in this process is enough (the
oracle's planning, not the simulator, is the cost: ~1-3 CPU s an episode). What it measured: docs/advisories.md
("Imitation of the oracle": the student reaches the rule's level on held-out sectors, not the oracle's).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import torch
import yaml
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from atc_torchrl.checkpoint import save_checkpoint
from atc_torchrl.models.policy import VALUE_KEY
from atc_torchrl.utils.seeding import derive_seed

log = logging.getLogger("atc_torchrl")
LABEL, RETURN = "label", "return"


@torch.no_grad()
def gather(env, oracle, episodes: int, gamma: float, student=None) -> TensorDict:
    """Play `episodes` whole episodes (each env the same number) -> flat [N] TensorDict of the active
    aircraft's observation, intruders, intruder_mask, the oracle's advisory (label) and the discounted return
    from that step. student: a policy module that flies instead of the oracle (DAgger); None: the oracle flies."""
    oracle.bind_env(env)
    td = env.reset()
    e = env.batch_size[0]
    quota = -(-episodes // e)
    taken = torch.zeros(e, dtype=torch.long)
    entries, where, rewards, dones = [], [], [], []
    t0 = shown = time.perf_counter()
    while bool((taken < quota).any()):
        td = oracle(td)
        agents = td.get("agents")
        label = agents.get("action").clone()
        keep = agents.get("mask") & (taken < quota).unsqueeze(-1)  # the episodes past an env's quota: not kept
        flat = agents.select("observation", "intruders", "intruder_mask")[keep]
        flat.set(LABEL, label[keep])
        entries.append(flat)
        where.append(keep.nonzero())  # (env, slot) of each entry, at this step
        if student is not None:
            td = student(td)
        out, td = env.step_and_maybe_reset(td)
        nxt = out.get(("next", "agents"))
        rewards.append(nxt.get("reward").squeeze(-1))
        dones.append(nxt.get("done").squeeze(-1))
        taken += out.get(("next", "done")).squeeze(-1)
        if time.perf_counter() - shown > 60:
            shown = time.perf_counter()
            log.info("imitation: %d / %d episodes, %.0f s", int(taken.clamp(max=quota).sum()), quota * e, shown - t0)
    returns = [g[w[:, 0], w[:, 1]] for g, w in zip(discounted_returns(rewards, dones, gamma), where)]
    width = max(x.get("intruders").shape[-2] for x in entries)
    data = torch.cat([_pad(x, width) for x in entries])
    data.set(RETURN, torch.cat(returns).unsqueeze(-1))
    return data


def discounted_returns(rewards: list, dones: list, gamma: float) -> list:
    """Per step t, every slot's discounted sum of its rewards from t to its episode's end (done at that step
    cuts it). rewards, dones: one [E, M] tensor per step, in order."""
    g, out = torch.zeros_like(rewards[0]), [None] * len(rewards)
    for t in range(len(rewards) - 1, -1, -1):  # over steps, not aircraft: each step is one vector operation
        g = rewards[t] + gamma * (~dones[t]) * g
        out[t] = g
    return out


def _pad(flat: TensorDict, width: int) -> TensorDict:
    k = flat.get("intruders").shape[-2]
    if k == width:
        return flat
    out = flat.clone()
    out.set("intruders", torch.nn.functional.pad(flat.get("intruders"), (0, 0, 0, width - k)), inplace=False)
    out.set("intruder_mask", torch.nn.functional.pad(flat.get("intruder_mask"), (0, width - k)), inplace=False)
    return out


def _cat(a: TensorDict, b: TensorDict) -> TensorDict:
    width = max(a.get("intruders").shape[-2], b.get("intruders").shape[-2])
    return torch.cat([_pad(a, width), _pad(b, width)])


def fit(loss, data: TensorDict, epochs: int, minibatch: int, lr: float, generator: torch.Generator) -> dict:
    """The actor to the labels (cross-entropy) and the critic to the returns (squared error), Adam; returns
    the last epoch's mean cross-entropy, agreement of the greedy action with the labels, and value error."""
    actor, critic = loss.actor_network, loss.critic_network
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    n = data.batch_size[0]
    for epoch in range(epochs):
        sums, count = torch.zeros(3), 0
        for idx in torch.randperm(n, generator=generator).split(minibatch):
            agents = data[idx]
            agents.set("mask", torch.ones(idx.numel(), dtype=torch.bool))
            td = TensorDict(agents=agents, batch_size=[idx.numel()])
            dist = actor.get_dist(td)
            label = agents.get(LABEL)
            ce = -dist.log_prob(label).mean()
            value = critic(td).get(VALUE_KEY)
            mse = (value - agents.get(RETURN)).pow(2).mean()
            optim.zero_grad(set_to_none=True)
            (ce + mse).backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optim.step()
            agree = (dist.logits.argmax(-1) == label).float().mean()
            sums += torch.stack([ce.detach(), agree.detach(), mse.detach()])
            count += 1
        means = (sums / max(count, 1)).tolist()
        log.info("imitation: epoch %d / %d: cross-entropy %.4f, agreement %.3f, value mse %.4f",
                 epoch + 1, epochs, *means)
    return dict(cross_entropy=means[0], agreement=means[1], value_mse=means[2])


def pretrain(loss, cfg, run_dir) -> dict:
    """Imitation before PPO (cfg.algo.imitation_episodes > 0; the Trainer calls it on a run's start, not on a
    resume): fits `loss`'s actor and critic in place, saves their weights in <run_dir>/checkpoints/imitation.pt
    and returns the last fit's report."""
    from atc_torchrl import make_env
    from atc_torchrl.oracle.planner import PlanConfig
    from atc_torchrl.oracle.policy import OraclePolicy

    algo, actor = cfg.algo, loss.actor_network
    env_cfg = {**dataclasses.asdict(cfg.env), "compile": False}  # episodes of a few envs: compiling costs more
    gen = torch.Generator().manual_seed(derive_seed(cfg.seed, "imitation/minibatches"))
    data, report, path = None, {}, Path(run_dir) / "checkpoints" / "imitation.pt"  # saved after each round
    for r in range(algo.imitation_rounds):
        env = make_env(num_envs=algo.imitation_envs, seed=derive_seed(cfg.seed, f"imitation/{r}"), **env_cfg)
        t0 = time.perf_counter()
        with set_exploration_type(ExplorationType.RANDOM):
            oracle = OraclePolicy(plan=PlanConfig(objective=algo.imitation_objective))
            new = gather(env, oracle, algo.imitation_episodes, algo.gamma, student=actor if r else None)
        data = new if data is None else _cat(data, new)  # DAgger: every label so far
        log.info("imitation: round %d / %d (%s flies): %d labels in %.0f s, %d in all", r + 1,
                 algo.imitation_rounds, "the network" if r else "the oracle", new.batch_size[0],
                 time.perf_counter() - t0, data.batch_size[0])
        report = fit(loss, data, algo.imitation_epochs, algo.minibatch_size, algo.lr, gen)
        _save(path, loss, cfg, {**report, "round": r + 1})
    log.info("imitation: the network's weights in %s (an init_from= or evaluate checkpoint=); PPO starts from "
             "them", path)
    return report


def start_network(loss, cfg, run_dir):
    """A new run's start (the Trainer calls it unless resuming): imitation when algo.imitation_episodes > 0;
    otherwise, under algo.kickstart=imitation, the init_from= weights saved as the run's teacher (the same
    checkpoints/imitation.pt), so that PPO fine-tunes a network imitation trained in an earlier run."""
    if cfg.algo.imitation_episodes:
        pretrain(loss, cfg, run_dir)
    elif cfg.algo.kickstart == "imitation":
        _save(Path(run_dir) / "checkpoints" / "imitation.pt", loss, cfg, {"from": cfg.init_from})


def _save(path: Path, loss, cfg, info: dict):
    """A weights-only checkpoint (evaluate and init_from read it), with what made it under "imitation"."""
    save_checkpoint(path, {"config": yaml.safe_dump(cfg.to_dict(), sort_keys=False), "loss": loss.state_dict(),
                           "imitation": info, "counters": {}, "tracker": {}})
