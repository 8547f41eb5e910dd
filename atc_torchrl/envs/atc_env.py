"""The TorchRL environment: E episodes of one sector (or a mix, case D), M aircraft slots each.

Slot k of an episode holds the k-th aircraft to enter (in arrival order) for the whole episode, so a slot
never holds two aircraft and the per-slot time series is one aircraft's trajectory (GAE per slot).
Keys and shapes follow docs/reference/contracts.md. The physics is a `Simulator` (atc_torchrl/sim/base.py)
chosen by env.simulator; everything else (scenario, observation, reward, LOS, statistics) is this class.
"""

from __future__ import annotations

import math
import time
import types

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.envs import features as F
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.envs.observation import encode, encode_compact, qualify
from atc_torchrl.envs.separation import (FAR, WIDTHS, active_width, closest_approach, separation_compact,
                                         separation_reward)
from atc_torchrl.envs.simulators import make_simulator
from atc_torchrl.errors import ConfigError, Interrupted, SimulatorError, report_failure
from atc_torchrl.sim.base import HOLD
from atc_torchrl.sim.dynamics import make_dynamics
from atc_torchrl.sim.scenario import arrival_gap_steps, draw_arrivals
from atc_torchrl.utils.memory import retain_freed_memory

STAT_KEYS = ("score", "los_aircraft", "los_pairs", "speed_changes", "aircraft", "intruder_overflow", "steps",
             "sector")  # sector: the episode's sector, an index into the case's (case D: 0 A, 1 B, 2 C)
STATE_KEYS = ("sector", "t", "route", "arrival", "s", "v", "acc", "pos", "entered", "left", "los", "success",
              "los_pairs", "speed_changes", "intruder_overflow")
OBS_KEYS = ("observation", "intruders", "intruder_mask", "mask", "position")  # under "agents", with done, terminated
# Keeping freed memory in the heap pays a little for large batches (compiled steps, case A, one thread: 732
# page faults and 1.5 ms system time per step of ~31 ms CPU at E = 1024, 18 and 0.05 ms kept; 140 and 0.3 ms
# at E = 256) and nothing at E = 30 (1 fault per step either way: glibc's adaptive thresholds reuse the
# blocks). It costs the whole process: a training run's update then fragments the heap for good (D2MAV's
# LSTM update at E = 30: 7 GB after 15 iterations, 13.5 GB and OOM-killed after 1,200 episodes, against
# 2.4 GB with glibc's defaults; VmRSS of the training process). `python scripts/heap_faults.py`, 2-core Xeon.
RETAIN_MIN_ENVS = 512
_new_td = TensorDict._new_unsafe  # the env's own fresh tensors, of the spec's shapes: no per-key validation


def _flags_out(d: dict) -> dict:
    """In a compiled graph, boolean results leave as float 0.0 / 1.0: a compiled CPU kernel writes bool outputs
    ~8x slower than float ones (measured: eight [1024, 30] bool outputs 3.5 ms, as float + .bool() 0.43 ms)."""
    if not torch.compiler.is_compiling():
        return d
    return {k: v.float() if isinstance(v, torch.Tensor) and v.dtype == torch.bool else v for k, v in d.items()}


def _flags_in(d: dict, keys) -> dict:
    """The other side of _flags_out: these keys back to bool (a no-op for an eager call)."""
    for k in keys:
        if d[k].dtype != torch.bool:
            d[k] = d[k].to(torch.bool)
    return d


def _traffic(st: dict):
    """The active aircraft of a state (bool and float masks) and their positions, zero where inactive."""
    active = st["entered"] & ~st["left"]
    activef = active.to(torch.float32)
    return active, activef, st["pos"] * activef.unsqueeze(-1)


STEP_FLAGS = ("entered", "left", "los", "success", "left_now", "entering", "done", "truncated")
OBS_FLAGS = ("mask", "agent_done", "agent_term", "done", "terminated", "truncated", "over_env", "any_over")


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
        self._obs_of = None  # which state _obs observes (_fingerprint): partial resets re-observe only new episodes
        self._obs_closest = False  # _obs was selected by distance (some ownship had more than K candidates)
        self._over_env = None  # [E] episodes of _obs with an ownship over K candidates
        self._selection = (False, None)  # (closest, over_env) of the last observation computed
        self._restored = False  # load_state_dict: the next full reset continues the restored episodes
        self._bs1, self._bs2 = torch.Size([num_envs]), torch.Size([num_envs, cfg.aircraft])
        self._all = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        # sync_free (the GPU path): no step reads a tensor on the host (full-width graphs, both intruder
        # selections merged on the device, done episodes restarted by mask in maybe_reset).
        self.sync_free = cfg.sync_free is True or (cfg.sync_free == "auto" and self.device.type == "cuda")
        if self.sync_free and not self.sim.restorable:
            raise ConfigError(f"env.sync_free (or a CUDA device) needs the batched simulator, not {self.sim.name}: "
                              "set env.simulator=vector, or run BlueSky on the CPU with env.sync_free=false")
        # A new episode starts with one aircraft per route: its first observation fits a compacted width
        # known now (the sync-free reset observes fresh episodes at it, not at M).
        self._routes_max = int(self.sectors.num_routes.max())
        self._fresh_width = next((w for w in WIDTHS if self._routes_max <= w < self.m), self.m)
        # auto: compiling pays off for batches (>= 16 episodes in this process), not for one episode.
        # A step is two graphs: the step (motion, separation, reward, LOS, departures, arrivals) and the
        # observation (intruder selection, features, flags, statistics), each specialised to the compacted
        # width; resets of some episodes observe those alone (any count of them: dynamic shapes).
        compile_ = self.sim.compilable and (cfg.compile is True or (cfg.compile == "auto" and num_envs >= 16))
        self.compiled = compile_
        if compile_ and num_envs >= RETAIN_MIN_ENVS:  # steps allocate tens of MB each: reuse the freed blocks
            retain_freed_memory()

        def wrap(method, dynamic=False):
            if not compile_:
                return method
            # A private copy of the function's code per env and graph: torch.compile keeps its graphs (and
            # their recompile limit) per code object, so envs of other shapes in this process share nothing.
            f = method.__func__
            own = types.FunctionType(f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__)
            return torch.compile(types.MethodType(own, self), dynamic=dynamic)

        self._step_fn = wrap(self._step_tensors)
        self._observe_fn = wrap(self._observe_tensors)
        self._observe_some_fn = wrap(self._observe_tensors, dynamic=True)
        self._closest_fn = wrap(self._closest_tensors)
        self._closest_some_fn = wrap(self._closest_tensors, dynamic=True)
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
    def _empty_state(self, n: int | None = None) -> TensorDict:
        """The whole simulator state as one TensorDict [E] (or [n]): partial resets and checkpoints are one line
        each."""
        e, m, dev = self.num_envs if n is None else n, self.m, self.device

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
                "episodes_started": int(self.episodes_started)}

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
        self._obs, self._obs_of = obs, None
        self.rng.set_state(saved["rng"])
        self.episodes_started = int(saved.get("episodes_started", 0))
        self._restored = True  # a collector's reset() now picks these episodes up instead of new ones
        return obs

    # ----- failures name the episode -----------------------------------------------------------------------
    def _failure(self, exc: Exception) -> SimulatorError:
        """One message that names what to replay (episode, env seed, case, sector, step) and the cause."""
        t = int(self.state["t"].max())
        where = getattr(self.sim, "describe", lambda: "")()
        msg = (f"{self.sim.name} simulator failed in episode {int(self.episodes_started) - 1} (env seed {self.seed_value}, "
               f"case {self.cfg.case}{', ' + where if where else ''}, step {t}): {type(exc).__name__}: {exc}")
        report_failure(msg)  # in a collector worker: the learner reads it and raises it (no hang, no guessing)
        return SimulatorError(msg)

    def _new_episodes(self, n: int) -> TensorDict:
        st = self._empty_state(n)
        ns = self.sectors.num_routes.shape[0]
        sector = torch.randint(0, ns, (n,), generator=self.rng, device=self.device)
        arrival, local = draw_arrivals(self.sectors.num_routes[sector], self.m, self.gap_min, self.gap_max, self.rng,
                                       self._routes_max)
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
        except (ConfigError, Interrupted):  # bad input, or a stop signal raised mid-step: not a simulator failure
            raise
        except Exception as exc:
            raise self._failure(exc) from exc

    def _reset_episodes(self, tensordict):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is not None and self.sync_free and self._obs is not None:
            return self._reset_by_mask(reset.reshape(self.num_envs))
        if reset is None and self._restored:
            self._restored = False
            return self._obs
        e = self.num_envs
        if reset is None or self._obs is None:
            self.state = self._new_episodes(e)
            self.episodes_started += e
            self.sim.start(self.state, None)
        else:
            idx = reset.reshape(e).nonzero().squeeze(-1)
            if idx.numel() == 0:  # torchrl asks after any per-agent done; no episode to restart
                return self._obs
            # The other episodes' observation is the last one (_obs) when nothing else changed since: same
            # state, not done, already counted (t > 0), and the same selection rule for the whole batch.
            keep = torch.ones(e, dtype=torch.bool, device=self.device)
            keep[idx] = False
            reuse = (self._obs_of is not None and self._obs_of == self._fingerprint()
                     and not bool((self._obs.get("done").squeeze(-1) & keep).any())
                     and not bool(((self.state.get("t") == 0) & keep).any()))
            fresh = self._new_episodes(idx.numel())
            self.state[idx] = fresh
            self.episodes_started += idx.numel()
            self.sim.start(self.state, idx)
            if reuse:
                obs = self._observe_restarted(idx, keep, fresh)
                if obs is not None:
                    return obs
        # Restarted episodes have nothing left and are not done; the others keep their flags.
        not_done = torch.zeros(e, 1, dtype=torch.bool, device=self.device)
        self._obs = self._observe(not_done, count_overflow=self.state.get("t") == 0)
        self._obs_of = self._fingerprint()
        self._obs_closest, self._over_env = self._selection
        return self._obs

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """After each step: sync_free restarts the done episodes by mask (no host check whether any is done,
        as torchrl's maybe_reset makes); otherwise torchrl's."""
        if not self.sync_free:
            return super().maybe_reset(tensordict)
        obs = self._guarded(self._reset_by_mask, tensordict.get("done").reshape(self.num_envs))
        return tensordict.update(obs)

    def _reset_by_mask(self, reset: torch.Tensor) -> TensorDictBase:
        """Episodes `reset` [E] restart, the others go on; -> the observation of all. Fixed shapes, nothing read
        on the host: every episode draws a fresh start (kept where reset) and is observed at the small width a
        start fits (one aircraft per route), merged into the last observation where reset. A fresh episode's
        intruders come in slot order (at most routes - 1 of them: none over K) even in a batch that selects by
        distance, which only an order-sensitive network (the LSTM baselines) could tell."""
        e = self.num_envs
        fresh = self._new_episodes(e)
        where = lambda old, new: torch.where(reset.view(-1, *(1,) * (old.dim() - 1)), new, old)  # noqa: E731
        self.state = self.state.apply(where, fresh)
        self.episodes_started = self.episodes_started + reset.sum()  # a device count until read
        self.sim.start(self.state, reset)
        not_done = torch.zeros(e, 1, dtype=torch.bool, device=self.device)
        o = _flags_in(self._observe_fn({k: fresh.get(k) for k in STATE_KEYS}, not_done, not_done, reset,
                                       self._fresh_width), OBS_FLAGS)
        self.state.set("intruder_overflow", torch.where(reset, o["overflow"], self.state.get("intruder_overflow")))
        self._obs = self._obs.apply(where, self._tds(o, self._sim_stats(), e)[0])
        self._obs_of = self._fingerprint()
        self._over_env = torch.where(reset, o["over_env"], self._over_env)
        return self._obs

    def _width(self, active: torch.Tensor) -> int:
        """The compacted width of the step's graphs (active_width); sync_free: always M (no host read)."""
        return self.m if self.sync_free else active_width(active)

    def _observe_restarted(self, idx, keep, fresh):
        """The reset observation when only episodes `idx` (drawn as `fresh`) are new: theirs is computed, the
        others' rows are the last observation's. None when the batch's selection rule changes (-> observe all)."""
        n = idx.numel()
        sub = {k: fresh.get(k) for k in STATE_KEYS}
        done, truncated = (torch.zeros(n, 1, dtype=torch.bool, device=self.device) for _ in range(2))
        o = self._observe_some_fn(sub, done, truncated, torch.ones(n, dtype=torch.bool, device=self.device),
                                  active_width(sub["entered"] & ~sub["left"]))
        _flags_in(o, OBS_FLAGS)
        closest = bool(o["any_over"]) or bool((self._over_env & keep).any())
        if closest != self._obs_closest:
            return None
        if closest:
            o["intruders"], o["intruder_maskf"] = self._closest_some_fn(sub)
        new_obs = self._tds(o, self._sim_stats(idx), n)[0]
        overflow = self.state.get("intruder_overflow").clone()
        overflow[idx] = o["overflow"]
        self.state.set("intruder_overflow", overflow)
        self._over_env = self._over_env.index_copy(0, idx, o["over_env"])
        self._obs = self._obs.apply(lambda old, new: old.index_copy(0, idx, new), new_obs)
        self._obs_of = self._fingerprint()
        return self._obs

    def _fingerprint(self):
        """Identifies the state tensors and their in-place versions: whether _obs still observes the state."""
        st = self.state
        return (id(st),) + tuple((id(t), t._version) for t in (st.get(k) for k in STATE_KEYS))

    def _step_episodes(self, tensordict):
        st = self.state
        action = tensordict.get(("agents", "action"))
        tensors = {k: st.get(k) for k in STATE_KEYS}
        step = self._step_tensors if self.sim.recording else self._step_fn  # recording: Python side effects
        new, x = step(tensors, action, self._width(self.active))
        _flags_in(new, STEP_FLAGS[:4])
        _flags_in(x, STEP_FLAGS[4:])
        for k, v in new.items():  # the graph's fresh tensors, of the state's shapes: no validation needed
            st._set_str(k, v, inplace=False, validated=True, non_blocking=False)
        self.sim.update(st, x["left_now"], x["entering"])
        # A second graph: inside one, the compiler recomputes the per-aircraft motion inside the pairwise loops.
        w = self._width(new["entered"] & ~new["left"])
        o = _flags_in(self._observe_fn({**tensors, **new}, x["done"], x["truncated"], self._all, w), OBS_FLAGS)
        st._set_str("intruder_overflow", o["overflow"], inplace=False, validated=True, non_blocking=False)
        obs, out = self._finish(o, x["reward"])
        self._obs, self._obs_of = obs, self._fingerprint()
        self._obs_closest, self._over_env = self._selection
        return out

    def _step_tensors(self, st: dict, action: torch.Tensor, w: int):
        """One decision step of every episode, tensors in and out (a graph the env compiles): the simulator
        flies, then separation (over the active aircraft, compacted to width w), reward, LOS, departures and
        arrivals."""
        cfg = self.cfg
        active = st["entered"] & ~st["left"]
        activef = active.to(torch.float32)
        s1, v1, acc1, p1 = self.sim.advance(st, action, active)
        if cfg.los_mode == "continuous" and w < self.m:  # few aircraft active: pairs of the active ones only
            d_close, los_pairs = separation_compact(st["pos"], p1, active, st["los_pairs"], cfg.los_nm, w)
        elif cfg.los_mode == "continuous":
            dpair = closest_approach(st["pos"], p1, activef)
            under = (dpair < cfg.los_nm).to(dpair.dtype).triu(1)
            d_close, los_pairs = dpair.amin(-1), torch.maximum(st["los_pairs"], under)
        else:  # authors: the selected intruders at the decision instant only
            q, dist, _, _, _ = qualify(self.sectors, st["route"], s1, p1, activef, cfg.selection)
            d_sel = torch.where(q > 0, dist, FAR)
            under = (d_sel < cfg.los_nm).float()
            los_pairs = torch.maximum(st["los_pairs"], torch.maximum(under, under.transpose(-1, -2)).triu(1))
            d_close = d_sel.amin(-1)

        # The reward for the step (active aircraft only), then LOS, removals, goals and the next arrivals.
        r = cfg.reward
        los_now = active & (d_close < cfg.los_nm)
        changed = active & (action != HOLD)
        reward = separation_reward(d_close, cfg.los_nm, r.alpha, r.delta, r.radius_nm) - r.psi * changed
        reward = torch.where(active, reward, 0.0)
        los = st["los"] | los_now
        reached = active & (s1 >= self.sectors.length[st["route"]] - cfg.goal_radius_nm)
        left_now = reached | (los_now if cfg.on_los == "remove" else torch.zeros_like(reached))
        t = st["t"] + 1
        entering = ~st["entered"] & (st["arrival"] == t.unsqueeze(-1))
        entered = st["entered"] | entering
        start = self.sectors.locate(st["route"], torch.zeros_like(s1))
        left = st["left"] | left_now
        new = dict(
            t=t, s=s1, v=v1, acc=acc1, pos=torch.where(entering.unsqueeze(-1), start, p1), entered=entered,
            left=left, los=los, success=st["success"] | (reached & ~los), los_pairs=los_pairs,
            speed_changes=st["speed_changes"] + changed.sum(-1),
        )
        episode_done = (entered & left).all(-1, keepdim=True)
        truncated = (t >= self.max_steps).unsqueeze(-1) & ~episode_done  # a safety net; never reached
        extra = dict(reward=reward.unsqueeze(-1), left_now=left_now, entering=entering, done=episode_done | truncated,
                     truncated=truncated)
        return _flags_out(new), _flags_out(extra)

    def precompile(self) -> float:
        """Compile now every graph a step of this batch can use (one per compacted width, WIDTHS and M),
        rather than at the first step that meets each width: for timing, or a run that must not stall.
        Uses freshly drawn episodes and leaves the env as it was (the graphs are pure). -> seconds spent."""
        if not self.compiled:
            return 0.0
        t0 = time.perf_counter()
        saved = self.rng.get_state()
        st = {k: v for k, v in self._new_episodes(self.num_envs).items()}  # few active: every width fits
        self.rng.set_state(saved)
        done, truncated = (torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device) for _ in range(2))
        hold = torch.full((self.num_envs, self.m), HOLD, dtype=torch.long, device=self.device)
        for w in sorted({self._fresh_width, self.m} if self.sync_free else {*(w for w in WIDTHS if w < self.m), self.m}):
            self._step_fn(st, hold, w)
            self._observe_fn(st, done, truncated, self._all, w)  # (two tensors: the graphs guard on aliasing)
        return time.perf_counter() - t0

    def observe(self) -> TensorDict:
        """The observation of the traffic as it is now, with no side effect: what a policy needs to advise a
        live sector (intruder selection, features, masks), e.g. between steps or for a latency benchmark."""
        none = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return self._observe(none, count_overflow=False, update=False)

    def _observe(self, episode_done, truncated=None, count_overflow=True, update=True) -> TensorDict:
        """The observation, done flags and statistics of the current state (fresh tensors, never views).
        count_overflow: True / False, or a [E] mask of the episodes whose observation is new."""
        st = self.state
        if truncated is None:
            truncated = torch.zeros_like(episode_done)
        if not isinstance(count_overflow, torch.Tensor):  # one graph for every case: always a mask
            count_overflow = self._all if count_overflow else ~self._all
        o = self._observe_fn({k: st.get(k) for k in STATE_KEYS}, episode_done, truncated, count_overflow,
                             self._width(self.active))
        _flags_in(o, OBS_FLAGS)
        if update:
            st.set("intruder_overflow", o["overflow"])
        return self._finish(o)[0]

    def _observe_tensors(self, st: dict, episode_done, truncated, count_overflow, w: int):
        """Intruder selection (in slot order; over the active aircraft compacted to width w), features, done
        flags and statistics of the state `st` [n]; "any_over": some ownship has more than K candidates (then
        the caller selects by distance)."""
        cfg, k = self.cfg, self.k
        active, activef, pos = _traffic(st)
        route, s = st["route"], st["s"]
        if cfg.selection.same_route_max is None and w < self.m:  # few aircraft active: pairs of those only
            own, intruders, maskf, count = encode_compact(self.sectors, route, s, st["v"], st["acc"], pos, activef,
                                                          cfg.selection, k, cfg.los_nm, w)
        else:  # all slots (the authors' same-route cap ranks by distance: on all slots, as it always did, for ties)
            q, dist, own_dx, int_dx, count = qualify(self.sectors, route, s, pos, activef, cfg.selection)
            own, intruders, maskf, _ = encode(self.sectors, route, s, st["v"], st["acc"], activef, q, dist, own_dx,
                                              int_dx, k, False, cfg.los_nm)
        over = count > k
        # count_overflow: a [n] mask of the episodes whose observation is new (all of them after a step)
        overflow = st["intruder_overflow"] + (count - k).clamp(min=0).sum(-1).long() * count_overflow
        n, m = active.shape
        # An aircraft is done from the step it leaves; a truncated episode ends every slot (no bootstrapping
        # into the next episode), but only a departure is terminal.
        agent_term = st["left"].unsqueeze(-1).clone()
        return _flags_out(dict(
            observation=own, intruders=intruders, intruder_maskf=maskf, mask=active, position=pos,
            agent_done=agent_term | truncated.unsqueeze(-1), agent_term=agent_term,
            done=episode_done.clone(), terminated=episode_done & ~truncated, truncated=truncated.clone(),
            score=st["success"].sum(-1), los_aircraft=st["los"].sum(-1), los_pairs=st["los_pairs"].sum((-1, -2)).long(),
            speed_changes=st["speed_changes"].clone(), aircraft=torch.full((n,), m, dtype=torch.long, device=s.device),
            intruder_overflow=overflow.clone(), steps=st["t"].clone(), sector=st["sector"].clone(),
            overflow=overflow, over_env=over.any(-1), any_over=over.any(),
        ))

    def _closest_tensors(self, st: dict):
        """The closest-K selection (the rare steps where some ownship of the batch has more than K candidates):
        intruders [n, M, K, 7] and their mask."""
        cfg = self.cfg
        active, activef, pos = _traffic(st)
        route, s = st["route"], st["s"]
        q, dist, own_dx, int_dx, _ = qualify(self.sectors, route, s, pos, activef, cfg.selection)
        _, intruders, maskf, _ = encode(self.sectors, route, s, st["v"], st["acc"], activef, q, dist, own_dx, int_dx,
                                        self.k, True, cfg.los_nm)
        return intruders, maskf

    def _finish(self, o: dict, reward=None):
        """-> (observation TensorDict, step output with the reward or None), after the rare closest-K case."""
        if self.sync_free:  # both selections, the closest-K one taken on the device where some ownship needs it
            closest = o["any_over"]
            intruders, maskf = self._closest_fn({k: self.state.get(k) for k in STATE_KEYS})
            o["intruders"] = torch.where(closest, intruders, o["intruders"])
            o["intruder_maskf"] = torch.where(closest, maskf, o["intruder_maskf"])
        elif closest := bool(o["any_over"]):
            o["intruders"], o["intruder_maskf"] = self._closest_fn({k: self.state.get(k) for k in STATE_KEYS})
        self._selection = closest, o["over_env"]  # how this observation selected its intruders
        return self._tds(o, self._sim_stats(), self.num_envs, reward)

    def _sim_stats(self, idx=None) -> dict:
        """The simulator's own per-episode statistics on the env's device (rows `idx`, or all)."""
        stats = {k: v.to(self.device) for k, v in self.sim.stats().items()}
        return stats if idx is None else {k: v[idx] for k, v in stats.items()}

    def _tds(self, o: dict, sim_stats: dict, n: int, reward=None):
        """The observation [n] (and the step output, with the reward) as TensorDicts of the spec's structure."""
        dev = self.device
        bs1 = self._bs1 if n == self.num_envs else torch.Size([n])
        bs2 = self._bs2 if n == self.num_envs else torch.Size([n, self.m])

        # 0.0 / 1.0 -> bool here: a compiled kernel's bool output is ~4x slower (and `> 0` ~5x slower than this)
        o["intruder_mask"] = o["intruder_maskf"].to(torch.bool)

        def build(with_reward):
            agents = {k: o[k] for k in OBS_KEYS}
            agents["done"], agents["terminated"] = o["agent_done"], o["agent_term"]
            if with_reward:
                agents["reward"] = reward
            stats = {**sim_stats, **{k: o[k] for k in STAT_KEYS}}
            return _new_td(
                {"agents": _new_td(agents, batch_size=bs2, device=dev),
                 "stats": _new_td(stats, batch_size=bs1, device=dev),
                 "done": o["done"], "terminated": o["terminated"], "truncated": o["truncated"]},
                batch_size=bs1, device=dev,
            )

        return build(False), (build(True) if reward is not None else None)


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
