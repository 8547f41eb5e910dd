"""The TorchRL environment: E episodes of one sector (or a mix, case D), M aircraft slots each.

Slot k of an episode holds the k-th aircraft to enter (in arrival order) for the whole episode, so a slot
never holds two aircraft and the per-slot time series is one aircraft's trajectory (GAE per slot).
Keys and shapes follow the contract of shared/DESIGN.md.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.envs import features as F
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.envs.observation import encode, qualify
from atc_torchrl.envs.separation import FAR, closest_approach, separation_reward
from atc_torchrl.sim.dynamics import make_dynamics
from atc_torchrl.sim.scenario import arrival_gap_steps, draw_arrivals
from atc_torchrl.sim.scenario_file import aircraft_ids
from atc_torchrl.sim.vector import HOLD, VectorKinematics

STAT_KEYS = ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft", "intruder_overflow", "steps")


class ATCEnv(EnvBase):
    """Speed advisories for every aircraft of a structured en-route sector (Brittain et al., D2MAV-A)."""

    batch_locked = True

    def __init__(self, cfg: EnvConfig, num_envs: int = 1, seed: int = 0, device="cpu", backend=None):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.cfg = cfg
        self.sectors = SectorSet(resolve_case(cfg.case)).to(self.device)
        self.dynamics = make_dynamics(cfg.performance, **cfg.dynamics)
        self.backend = backend or VectorKinematics(self.dynamics, cfg.step_s)
        self.gap_min, self.gap_max = arrival_gap_steps(cfg.arrival_min_s, cfg.arrival_max_s, cfg.step_s)
        self.num_envs, self.m, self.k = num_envs, cfg.aircraft, cfg.max_intruders
        self.acids = aircraft_ids(cfg.aircraft)  # slot k's callsign in BlueSky and in exported scenarios
        # Every aircraft flies at >= the envelope's minimum speed, so an episode ends within this many steps.
        longest = float(self.sectors.length.max())
        self.max_steps = self.gap_max * cfg.aircraft + math.ceil(longest * 3600 / self.dynamics.tas_min / cfg.step_s) + 2
        self._make_specs()
        self.state = self._empty_state()
        self._obs = None  # the last observation, returned by resets that touch no episode
        wrap = (lambda f: torch.compile(f, dynamic=False)) if cfg.compile else (lambda f: f)
        self._motion = wrap(self._motion_eager)
        self._qualify = wrap(qualify)
        self._encode = wrap(encode)
        self.set_seed(seed)

    # ----- specs -----------------------------------------------------------------------------------------
    def _make_specs(self):
        e, m, k, dev = self.num_envs, self.m, self.k, self.device

        def flag(*shape):
            return Categorical(2, shape=torch.Size(shape), dtype=torch.bool, device=dev)

        agents = Composite(
            observation=Unbounded((e, m, F.OWN_FEATURES), device=dev),
            intruders=Unbounded((e, m, k, F.INT_FEATURES), device=dev),
            intruder_mask=flag(e, m, k),
            mask=flag(e, m),
            position=Unbounded((e, m, 2), device=dev),
            shape=(e, m),
            device=dev,
        )
        stats = Composite(
            {key: Unbounded((e,), dtype=torch.int64, device=dev) for key in STAT_KEYS}, shape=(e,), device=dev
        )
        self.observation_spec = Composite(agents=agents, stats=stats, shape=(e,), device=dev)
        self.action_spec = Composite(
            agents=Composite(action=Categorical(3, shape=(e, m), device=dev), shape=(e, m), device=dev),
            shape=(e,),
            device=dev,
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((e, m, 1), device=dev), shape=(e, m), device=dev), shape=(e,), device=dev
        )
        self.done_spec = Composite(
            done=flag(e, 1),
            terminated=flag(e, 1),
            truncated=flag(e, 1),
            agents=Composite(done=flag(e, m, 1), terminated=flag(e, m, 1), shape=(e, m), device=dev),
            shape=(e,),
            device=dev,
        )

    # ----- state -----------------------------------------------------------------------------------------
    def _empty_state(self) -> TensorDict:
        """The whole simulator state as one TensorDict [E]: partial resets and checkpoints are one line each."""
        e, m, dev = self.num_envs, self.m, self.device

        def z(dtype, *shape):
            return torch.zeros(e, *shape, dtype=dtype, device=dev)

        return TensorDict(
            sector=z(torch.long),
            t=z(torch.long),
            route=z(torch.long, m),  # global route index (SectorSet)
            arrival=z(torch.long, m),  # step at which the slot's aircraft enters
            s=z(torch.float32, m),  # distance flown along the route (nm)
            v=z(torch.float32, m),  # TAS (kt)
            acc=z(torch.float32, m),  # kt/s at the end of the last step
            pos=z(torch.float32, m, 2),  # local x, y (nm)
            entered=z(torch.bool, m),
            left=z(torch.bool, m),  # reached the goal or removed
            los=z(torch.bool, m),  # suffered a loss of separation
            success=z(torch.bool, m),  # reached the goal without LOS
            los_pairs=z(torch.float32, m, m),  # 1.0: distinct pair (i < j) came under the minimum (float: fast)
            speed_changes=z(torch.long),
            intruder_overflow=z(torch.long),
            batch_size=[e],
            device=dev,
        )

    @property
    def active(self) -> torch.Tensor:
        return self.state["entered"] & ~self.state["left"]

    def _set_seed(self, seed: int | None):
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed or 0))

    def _new_episodes(self, n: int) -> TensorDict:
        st = self._empty_state()[:n].clone()
        ns = self.sectors.num_routes.shape[0]
        sector = torch.randint(0, ns, (n,), generator=self.rng, device=self.device)
        arrival, local = draw_arrivals(self.sectors.num_routes[sector], self.m, self.gap_min, self.gap_max, self.rng)
        st["sector"] = sector
        st["arrival"] = arrival
        st["route"] = self.sectors.route_offset[sector].unsqueeze(-1) + local
        st["v"] = torch.full_like(st["v"], self.dynamics.tas_init)
        st["entered"] = arrival == 0
        st["pos"] = self.sectors.locate(st["route"], st["s"]) * st["entered"].unsqueeze(-1)
        return st

    # ----- TorchRL hooks -----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None or self._obs is None:
            self.state = self._new_episodes(self.num_envs)
            self._begin_episodes(None)
        else:
            idx = reset.reshape(self.num_envs).nonzero().squeeze(-1)
            if idx.numel() == 0:  # torchrl asks after any per-agent done; no episode to restart
                return self._obs
            self.state[idx] = self._new_episodes(idx.numel())
            self._begin_episodes(idx)
        # Restarted episodes have nothing left and are not done; the others keep their flags.
        not_done = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        self._obs = self._observe(not_done, count_overflow=self.state["t"] == 0)
        return self._obs

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg, st = self.cfg, self.state
        action = tensordict.get(("agents", "action"))
        active = self.active
        activef = active.to(torch.float32)
        s1, v1, acc1, p1, d_close, los_pairs = self._motion(
            st["s"], st["v"], st["route"], st["pos"], action, activef, st["los_pairs"]
        )
        if cfg.los_mode == "instant_relevant":  # authors: the selected intruders at the decision instant only
            q, dist, _, _, _ = self._qualify(self.sectors, st["route"], s1, p1, activef, cfg.selection)
            d_sel = torch.where(q > 0, dist, FAR)
            under = (d_sel < cfg.los_nm).float()
            los_pairs = torch.maximum(st["los_pairs"], torch.maximum(under, under.transpose(-1, -2)).triu(1))
            d_close = d_sel.amin(-1)
        st["los_pairs"] = los_pairs

        # The reward for the step (active aircraft only), then LOS, removals, goals and the next arrivals.
        r = cfg.reward
        los_now = active & (d_close < cfg.los_nm)
        changed = active & (action != HOLD)
        reward = separation_reward(d_close, cfg.los_nm, r.alpha, r.delta, r.radius_nm) - r.psi * changed
        reward = torch.where(active, reward, 0.0)
        st["s"], st["v"], st["acc"], st["pos"] = s1, v1, acc1, p1
        st["los"] |= los_now
        st["speed_changes"] += changed.sum(-1)
        reached = active & (s1 >= self.sectors.length[st["route"]] - cfg.goal_radius_nm)
        left_now = reached | (los_now if cfg.on_los == "remove" else torch.zeros_like(reached))
        st["success"] |= reached & ~st["los"]
        st["left"] |= left_now
        st["t"] += 1
        entering = ~st["entered"] & (st["arrival"] == st["t"].unsqueeze(-1))
        st["entered"] |= entering
        start = self.sectors.locate(st["route"], torch.zeros_like(s1))
        st["pos"] = torch.where(entering.unsqueeze(-1), start, st["pos"])
        self._sync(left_now, entering)
        episode_done = (st["entered"] & st["left"]).all(-1, keepdim=True)
        truncated = (st["t"] >= self.max_steps).unsqueeze(-1) & ~episode_done  # a safety net; never reached
        out = self._observe(episode_done | truncated, truncated)
        out.set(("agents", "reward"), reward.unsqueeze(-1))
        self._obs = out.exclude(("agents", "reward"))
        return out

    def _motion_eager(self, s, v, route, pos, action, activef, los_pairs):
        """Kinematics over one step, every pair's closest approach during it, the distinct LOS pairs."""
        s1, v1, acc1 = self.backend.advance(s, v, action, activef > 0)
        p1 = self.sectors.locate(route, s1)
        return (s1, v1, acc1, p1) + self._separation(pos, p1, activef, los_pairs)

    def _separation(self, p0, p1, activef, los_pairs):
        """Each aircraft's closest distance to any other over the step, and the distinct LOS pairs so far."""
        dpair = closest_approach(p0, p1, activef)
        under = (dpair < self.cfg.los_nm).to(dpair.dtype).triu(1)
        return dpair.amin(-1), torch.maximum(los_pairs, under)

    # Backend hooks: the fast simulator is the state itself; BlueSky (envs/bluesky_env.py) mirrors the events.
    def _begin_episodes(self, idx: torch.Tensor | None):
        """Episodes `idx` (None: all) were just drawn into the state."""

    def _sync(self, left_now: torch.Tensor, entering: torch.Tensor):
        """After a step: aircraft that left the sector, aircraft that enter it now."""

    def _observe(self, episode_done, truncated=None, count_overflow=True) -> TensorDict:
        """The observation, done flags and statistics of the current state (fresh tensors, never views)."""
        cfg, st = self.cfg, self.state
        active = self.active
        activef = active.to(torch.float32)
        pos = st["pos"] * activef.unsqueeze(-1)
        route, s = st["route"], st["s"]
        q, dist, own_dx, int_dx, count = self._qualify(self.sectors, route, s, pos, activef, cfg.selection)
        closest = bool((count > self.k).any())  # rare: only then sort by distance
        own, intruders, maskf, _ = self._encode(
            self.sectors, route, s, st["v"], st["acc"], activef, q, dist, own_dx, int_dx, self.k, closest, cfg.los_nm
        )
        # count_overflow: True, or a [E] mask of the episodes whose observation is new (the restarted ones)
        st["intruder_overflow"] += (count - self.k).clamp(min=0).sum(-1).long() * count_overflow
        e, m = self.num_envs, self.m
        stats = TensorDict(
            score=st["success"].sum(-1),
            los_aircraft=st["los"].sum(-1),
            los_pairs=st["los_pairs"].sum((-1, -2)).long(),
            speed_changes=st["speed_changes"].clone(),
            aircraft=torch.full((e,), m, dtype=torch.long, device=self.device),
            intruder_overflow=st["intruder_overflow"].clone(),
            steps=st["t"].clone(),
            batch_size=[e],
        )
        if truncated is None:
            truncated = torch.zeros_like(episode_done)
        # An aircraft is done from the step it leaves; a truncated episode ends every slot (no bootstrapping
        # into the next episode), but only a departure is terminal.
        agent_term = st["left"].unsqueeze(-1).clone()
        agent_done = agent_term | truncated.unsqueeze(-1)
        agents = TensorDict(
            observation=own,
            intruders=intruders,
            intruder_mask=maskf > 0,
            mask=active,
            position=pos,
            done=agent_done,
            terminated=agent_term,
            batch_size=[e, m],
        )
        return TensorDict(
            agents=agents,
            stats=stats,
            done=episode_done,
            terminated=episode_done & ~truncated,
            truncated=truncated,
            batch_size=[e],
            device=self.device,
        )


def make_env(
    case: str = "A",
    num_envs: int = 1,
    aircraft: int = 30,
    backend: str = "vector",
    seed: int = 0,
    device="cpu",
    **overrides,
) -> ATCEnv:
    """The environment of the contract (shared/DESIGN.md); `overrides` are EnvConfig fields.

    backend: "vector" (fast, batched) or "bluesky" (BlueSky flies the traffic; num_envs must be 1).
    """
    from atc_torchrl.errors import ConfigError

    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ConfigError(f"num_envs = {num_envs!r}: must be a positive integer")
    cfg = EnvConfig.from_dict({"case": case, "aircraft": aircraft, "backend": backend, **overrides})
    if cfg.backend == "bluesky":
        from atc_torchrl.envs.bluesky_env import BlueSkyEnv

        return BlueSkyEnv(cfg, num_envs=num_envs, seed=seed, device=device)
    return ATCEnv(cfg, num_envs=num_envs, seed=seed, device=device)
