"""The TorchRL environment: E episodes of one sector (or a mix, case D), M aircraft slots each.

Slot k of an episode holds the k-th aircraft to enter (in arrival order) for the whole episode, so a slot
never holds two aircraft and the per-slot time series is one aircraft's trajectory (GAE per slot).
Keys and shapes follow docs/reference/contracts.md. The physics is a `Simulator` (atc_torchrl/sim/base.py)
chosen by env.simulator; everything else (scenario, observation, reward, LOS, statistics) is this class.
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
from atc_torchrl.envs.simulators import make_simulator
from atc_torchrl.errors import ConfigError, SimulatorError, report_failure
from atc_torchrl.sim.base import HOLD
from atc_torchrl.sim.dynamics import make_dynamics
from atc_torchrl.sim.scenario import arrival_gap_steps, draw_arrivals

STAT_KEYS = ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft", "intruder_overflow", "steps")


class ATCEnv(EnvBase):
    """Speed advisories for every aircraft of a structured en-route sector (Brittain et al., D2MAV-A)."""

    batch_locked = True

    def __init__(self, cfg: EnvConfig, num_envs: int = 1, seed: int = 0, device="cpu", sim=None):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.cfg = cfg
        self.sectors = SectorSet(resolve_case(cfg.case)).to(self.device)
        self.dynamics = make_dynamics(cfg.performance, **cfg.dynamics)
        self.sim = sim or make_simulator(cfg, self.sectors, self.dynamics, num_envs)
        self.gap_min, self.gap_max = arrival_gap_steps(cfg.arrival_min_s, cfg.arrival_max_s, cfg.step_s)
        self.num_envs, self.m, self.k = num_envs, cfg.aircraft, cfg.max_intruders
        self.episodes_started = 0  # with the env seed, names an episode to replay (failure messages)
        # Every aircraft flies at >= the envelope's minimum speed, so an episode ends within this many steps.
        longest = float(self.sectors.length.max())
        self.max_steps = self.gap_max * cfg.aircraft + math.ceil(longest * 3600 / self.dynamics.tas_min / cfg.step_s) + 2
        self._make_specs()
        self.state = self._empty_state()
        self._obs = None  # the last observation, returned by resets that touch no episode
        self._restored = False  # load_state_dict: the next full reset continues the restored episodes
        # auto: compiling pays off for batches (>= 16 episodes in this process), not for one episode
        compile_ = self.sim.compilable and (cfg.compile is True or (cfg.compile == "auto" and num_envs >= 16))
        wrap = (lambda f: torch.compile(f, dynamic=False)) if compile_ else (lambda f: f)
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
            {key: Unbounded((e,), dtype=torch.int64, device=dev) for key in STAT_KEYS + self.sim.stat_keys},
            shape=(e,), device=dev,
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
        self.seed_value = int(seed or 0)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(self.seed_value)

    # ----- resume: the episodes in flight, as tensors ---------------------------------------------------
    def state_dict(self) -> dict | None:
        """The traffic state, the last observation and the scenario generator; None when the simulator keeps
        state of its own (BlueSky): a resumed run then starts fresh episodes."""
        if not self.sim.restorable or self._obs is None:
            return None
        return {"state": self.state.to_dict(), "obs": self._obs.to_dict(), "rng": self.rng.get_state(),
                "episodes_started": self.episodes_started}

    def load_state_dict(self, saved: dict) -> TensorDict:
        """Continue the episodes of `state_dict()`; -> the current observation. A state of another shape
        (other aircraft count, episodes per process or intruder cap) is a ConfigError naming the fix."""
        state = TensorDict(saved["state"], batch_size=self.batch_size, device=self.device)
        obs = TensorDict(saved["obs"], device=self.device).auto_batch_size_(batch_dims=2)
        want = self._empty_state()
        bad = [k for k in want.keys() if k not in state.keys() or state[k].shape != want[k].shape]
        if bad or obs.get(("agents", "intruders")).shape != self.observation_spec["agents", "intruders"].shape:
            raise ConfigError(
                f"the saved episodes do not fit this environment ({bad[:3] or 'intruder slots'} differ): "
                "resume with the env config the checkpoint was written with, or start a new run with init_from="
            )
        self.state = state
        obs.batch_size = self.batch_size
        self._obs = obs
        self.rng.set_state(saved["rng"])
        self.episodes_started = int(saved.get("episodes_started", 0))
        self._restored = True  # a collector's reset() now picks these episodes up instead of new ones
        return obs

    # ----- failures name the episode -----------------------------------------------------------------------
    def _failure(self, exc: Exception) -> SimulatorError:
        """One message that names what to replay (episode, env seed, case, sector, step) and the cause."""
        t = int(self.state["t"].max())
        where = getattr(self.sim, "describe", lambda: "")()
        msg = (f"{self.sim.name} simulator failed in episode {self.episodes_started - 1} (env seed {self.seed_value}, "
               f"case {self.cfg.case}{', ' + where if where else ''}, step {t}): {type(exc).__name__}: {exc}")
        report_failure(msg)  # in a collector worker: the learner reads it and raises it (no hang, no guessing)
        return SimulatorError(msg)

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
        return self._guarded(self._reset_episodes, tensordict)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._guarded(self._step_episodes, tensordict)

    def _guarded(self, fn, tensordict):
        """A failure inside the scenario or the simulator becomes one SimulatorError naming the episode."""
        try:
            return fn(tensordict)
        except ConfigError:
            raise
        except Exception as exc:
            raise self._failure(exc) from exc

    def _reset_episodes(self, tensordict):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None and self._restored:
            self._restored = False
            return self._obs
        if reset is None or self._obs is None:
            self.state = self._new_episodes(self.num_envs)
            self.episodes_started += self.num_envs
            self.sim.start(self.state, None)
        else:
            idx = reset.reshape(self.num_envs).nonzero().squeeze(-1)
            if idx.numel() == 0:  # torchrl asks after any per-agent done; no episode to restart
                return self._obs
            self.state[idx] = self._new_episodes(idx.numel())
            self.episodes_started += idx.numel()
            self.sim.start(self.state, idx)
        # Restarted episodes have nothing left and are not done; the others keep their flags.
        not_done = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        self._obs = self._observe(not_done, count_overflow=self.state["t"] == 0)
        return self._obs

    def _step_episodes(self, tensordict):
        cfg, st = self.cfg, self.state
        action = tensordict.get(("agents", "action"))
        active = self.active
        activef = active.to(torch.float32)
        s1, v1, acc1, p1, d_close, los_pairs = self._motion(st, action, activef)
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
        self.sim.update(st, left_now, entering)
        episode_done = (st["entered"] & st["left"]).all(-1, keepdim=True)
        truncated = (st["t"] >= self.max_steps).unsqueeze(-1) & ~episode_done  # a safety net; never reached
        out = self._observe(episode_done | truncated, truncated)
        out.set(("agents", "reward"), reward.unsqueeze(-1))
        self._obs = out.exclude(("agents", "reward"))
        return out

    def _motion_eager(self, st, action, activef):
        """The simulator flies one step; every pair's closest approach during it, the distinct LOS pairs."""
        s1, v1, acc1, p1 = self.sim.advance(st, action, activef > 0)
        return (s1, v1, acc1, p1) + self._separation(st["pos"], p1, activef, st["los_pairs"])

    def _separation(self, p0, p1, activef, los_pairs):
        """Each aircraft's closest distance to any other over the step, and the distinct LOS pairs so far."""
        dpair = closest_approach(p0, p1, activef)
        under = (dpair < self.cfg.los_nm).to(dpair.dtype).triu(1)
        return dpair.amin(-1), torch.maximum(los_pairs, under)

    def observe(self) -> TensorDict:
        """The observation of the traffic as it is now, with no side effect: what a policy needs to advise a
        live sector (intruder selection, features, masks), e.g. between steps or for a latency benchmark."""
        none = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return self._observe(none, count_overflow=False)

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
            **{k: v.to(self.device) for k, v in self.sim.stats().items()},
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
    simulator: str = "vector",
    seed: int = 0,
    device="cpu",
    **overrides,
) -> ATCEnv:
    """The environment of the contract (docs/reference/contracts.md); `overrides` are EnvConfig fields.

    simulator: "vector" (fast, batched) or "bluesky" (BlueSky flies the traffic; num_envs must be 1).
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ConfigError(f"num_envs = {num_envs!r}: must be a positive integer")
    cfg = EnvConfig.from_dict({"case": case, "aircraft": aircraft, "simulator": simulator, **overrides})
    return ATCEnv(cfg, num_envs=num_envs, seed=seed, device=device)
