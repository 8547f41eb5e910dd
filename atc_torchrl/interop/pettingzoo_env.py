"""A PettingZoo ParallelEnv view of ATCEnv: one agent per aircraft, over one episode stream.

    from atc_torchrl.interop.pettingzoo_env import ATCParallelEnv
    env = ATCParallelEnv(case="B", aircraft=30, traffic=2)       # any EnvConfig field, as make_env takes them
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step({a: 1 for a in env.agents})  # all hold

- `possible_agents` are the M aircraft slots "aircraft_0" .. "aircraft_{M-1}" (slot k = the episode's k-th
  arrival); `agents` are the aircraft in the sector now: an agent appears on the step its aircraft enters
  and leaves on the step it reaches its goal or is removed after a loss of separation (terminated), or when
  the episode is cut at the env's step limit (truncated).
- Observation (a gymnasium Dict, widths from the env's observation spec): "observation" [F_own] the ownship
  features, "intruders" [K, F_int] the intruder features (real ones first, zero padding), "intruder_mask"
  [K] int8 (1 = a real intruder). Action Discrete(3): 0 decelerate, 1 hold, 2 accelerate; actions of agents
  not in `agents` are ignored, and a live agent given none holds.
- Reward: the env's per-aircraft reward of the step. On the step an episode ends every returned agent's
  info holds "episode": the episode's statistics (score = aircraft that reached their goal without a loss
  of separation, los_aircraft, ...); `episodes` keeps them all.
- A step's dicts hold the agents that acted and those that appeared (reward 0). Should every aircraft have
  left while more are still to enter (rare: an empty sector between arrivals), the step flies the empty
  sector on to the next arrival (no reward for anyone), so `agents` is empty only once the episode ended.
- `reset(seed=s)` starts the episode stream of `make_env(..., seed=s)`: its episodes, in order, are those
  our own rollouts of one environment (`evaluation.rollout.play`) play with that env seed.
- pad_reset=True: reset also returns zero observations and empty infos for the aircraft not yet in the
  sector, as TorchRL's PettingZooWrapper needs (it reads every possible agent at reset; examples/).
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict

from atc_torchrl.envs import make_env
from atc_torchrl.sim.base import HOLD

OBS_KEYS = ("observation", "intruders", "intruder_mask")


class ATCParallelEnv(ParallelEnv):
    """ATCEnv (one episode at a time) with one PettingZoo agent per aircraft; see the module docstring."""

    metadata = {"name": "atc_torchrl_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, case: str = "A", aircraft: int = 30, simulator: str = "vector", seed: int = 0,
                 device="cpu", pad_reset: bool = False, **env_fields):
        self.env = make_env(case, num_envs=1, aircraft=aircraft, simulator=simulator, seed=seed, device=device,
                            **env_fields)
        self.render_mode = None
        self.pad_reset = pad_reset
        spec = self.env.observation_spec["agents"]
        own, (k, f) = spec["observation"].shape[-1], spec["intruders"].shape[-2:]
        self.possible_agents = [f"aircraft_{i}" for i in range(self.env.m)]
        self._slot = {a: i for i, a in enumerate(self.possible_agents)}
        # one Dict and one Discrete for every agent: the same objects on each call, as the API asks
        self._observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (own,), np.float32),
            "intruders": spaces.Box(-np.inf, np.inf, (k, f), np.float32),
            "intruder_mask": spaces.MultiBinary(k),
        })
        self._action_space = spaces.Discrete(3)
        self.agents: list[str] = []
        self.episodes: list[dict] = []  # the statistics of every finished episode, in order
        self._hold = torch.full((1, self.env.m), HOLD, dtype=torch.long, device=self.env.device)

    def observation_space(self, agent):
        return self._observation_space

    def action_space(self, agent):
        return self._action_space

    def _arrays(self, td) -> dict:
        """The step's observation as numpy arrays over the M slots (copies: the caller may keep them)."""
        a = td.get("agents")
        out = {k: a.get(k)[0].cpu().numpy().copy() for k in OBS_KEYS}
        out["intruder_mask"] = out["intruder_mask"].astype(np.int8)
        return out

    def _observations(self, arrays: dict, agents) -> dict:
        # per agent by the API's design: views into the step's arrays, no per-aircraft computation
        return {a: {k: arrays[k][self._slot[a]] for k in OBS_KEYS} for a in agents}

    def _live(self, td) -> list[str]:
        mask = td.get(("agents", "mask"))[0].cpu().numpy()
        return [self.possible_agents[i] for i in np.flatnonzero(mask)]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """The next episode of the stream (seed: restart the stream of that env seed). options: unused."""
        if seed is not None:
            self.env.set_seed(seed)
        td = self.env.reset()
        self.agents = self._live(td)
        keys = self.possible_agents if self.pad_reset else self.agents
        return self._observations(self._arrays(td), keys), {a: {} for a in keys}

    def step(self, actions: dict):
        if not self.agents:  # the episode ended: reset() starts the next one
            return {}, {}, {}, {}, {}
        action = self._hold.clone()
        live = set(self.agents)
        given = [a for a in actions if a in live]
        if given:
            values = torch.as_tensor([int(actions[a]) for a in given], dtype=torch.long)
            if bool(((values < 0) | (values > 2)).any()):
                raise ValueError(f"actions {dict(zip(given, values.tolist()))}: each must be 0 decelerate, 1 hold or "
                                 "2 accelerate")
            action[0, [self._slot[a] for a in given]] = values
        nxt = self._advance(action)
        acted = self.agents
        idx = [self._slot[a] for a in acted]
        reward = nxt.get(("agents", "reward"))[0, idx, 0].tolist()
        left = nxt.get(("agents", "terminated"))[0, idx, 0].tolist()
        ended, truncated = bool(nxt.get("done")), bool(nxt.get("truncated"))
        while not ended and not bool(nxt.get(("agents", "mask")).any()):  # an empty sector: on to the next arrival
            nxt = self._advance(self._hold)
            ended, truncated = bool(nxt.get("done")), bool(nxt.get("truncated"))
        self.agents = [] if ended else self._live(nxt)
        appeared = [a for a in self.agents if a not in live]
        keys = acted + appeared
        rewards = {**dict(zip(acted, reward)), **dict.fromkeys(appeared, 0.0)}
        terminations = {**dict(zip(acted, left)), **dict.fromkeys(appeared, False)}
        truncations = {a: truncated and not terminations[a] for a in keys}
        infos = {a: {} for a in keys}
        if ended:
            stats = {k: int(v) for k, v in nxt.get("stats").items()}
            self.episodes.append(stats)
            infos = {a: {"episode": stats} for a in keys}
        return self._observations(self._arrays(nxt), keys), rewards, terminations, truncations, infos

    def _advance(self, action):
        td = TensorDict({"agents": TensorDict({"action": action}, batch_size=[1, self.env.m])}, batch_size=[1],
                        device=self.env.device)
        return self.env.step(td).get("next")

    def close(self):
        self.env.close(raise_if_closed=False)


def parallel_env(**kwargs) -> ATCParallelEnv:
    """PettingZoo's usual factory name."""
    return ATCParallelEnv(**kwargs)


def stack(observations: dict, agents) -> tuple:
    """The observations of `agents` stacked in slot order -> (agents in that order, observation [N, F_own],
    intruders [N, K, F_int], intruder_mask [N, K] bool): an array policy's inputs (interop/policy.py)."""
    order = sorted(agents, key=lambda a: int(a.rsplit("_", 1)[1]))
    if not order:
        return order, None, None, None
    arrays = [np.stack([observations[a][k] for a in order]) for k in OBS_KEYS]
    return order, arrays[0], arrays[1], arrays[2].astype(bool)


def act(policy, observations: dict, agents) -> dict:
    """{agent: action} of an array policy (TorchPolicy, OnnxPolicy) for the live `agents`."""
    order, *inputs = stack(observations, agents)
    return dict(zip(order, np.asarray(policy(*inputs)).tolist())) if order else {}


def play_episodes(env: ATCParallelEnv, policy, episodes: int, seed: int | None = None) -> list[dict]:
    """Play `episodes` whole episodes of an array policy through the view (seed: restart the stream first)
    -> their statistics, in order."""
    start = len(env.episodes)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed if i == 0 else None)
        while env.agents:
            obs = env.step(act(policy, obs, env.agents))[0]
    return env.episodes[start:]
