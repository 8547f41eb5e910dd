"""The TorchRL environment: E episodes of one sector (or a mix, case D), M aircraft slots each.

Slot k of an episode holds the k-th aircraft to enter (in arrival order) for the whole episode, so a slot
never holds two aircraft and the per-slot time series is one aircraft's trajectory (GAE per slot).
Keys and shapes follow docs/reference/contracts.md (layout.py). The motion is a `Simulator`
(atc_torchrl/sim/base.py) chosen by env.simulator; the step's physics (LOS, reward, departures, done) are
the pure functions of physics.py; the reset paths are resets.py, the compile plumbing compiled.py. This
class holds the state and runs the step and the observation (intruder selection, features, statistics).
"""
from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from atc_torchrl.airspace import SectorSet, resolve_case
from atc_torchrl.envs import advisory as A
from atc_torchrl.envs import layout
from atc_torchrl.envs import physics as P
from atc_torchrl.envs.compiled import OBS_FLAGS, STEP_FLAGS, compiled, flags_in, flags_out
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.envs.layout import STATE_KEYS
from atc_torchrl.envs.observation import encode, encode_compact, qualify
from atc_torchrl.envs.resets import EpisodeResets
from atc_torchrl.envs.separation import WIDTHS, active_width
from atc_torchrl.envs.simulators import make_simulator
from atc_torchrl.errors import ConfigError, Interrupted, SimulatorError, report_failure
from atc_torchrl.sim.base import HOLD
from atc_torchrl.sim.dynamics import make_dynamics
from atc_torchrl.sim.capacity import report_capacity
from atc_torchrl.sim.scenario import arrival_gap_steps, traffic_range
from atc_torchrl.utils.memory import retain_freed_memory

# Compiled steps of this many episodes and more keep freed memory in the heap (retain_freed_memory): their
# tens of MB a step reuse the freed blocks. Not below: it costs the whole process (a training update then
# fragments the heap for good), and small batches gain nothing. Figures: docs/benchmarks.md.
RETAIN_MIN_ENVS = 512


class ATCEnv(EpisodeResets, EnvBase):
    """Speed advisories for every aircraft of a structured en-route sector (Brittain et al., D2MAV-A)."""

    batch_locked = True

    def __init__(self, cfg: EnvConfig, num_envs: int = 1, seed: int = 0, device="cpu", sim=None):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.cfg = cfg
        self.sectors = SectorSet(resolve_case(cfg.case)).to(self.device)
        self.dynamics = make_dynamics(cfg.performance, **cfg.dynamics)
        self.sim = sim or make_simulator(cfg, self.sectors, self.dynamics, num_envs)
        lo, hi = traffic_range(cfg.traffic)
        # a fixed multiplier scales the gap bounds (the same draws as env.arrival_*_s set to them); a range
        # is drawn per episode (draw_arrivals)
        self.traffic = None if lo == hi else (lo, hi)
        scale = lo if lo == hi else 1.0
        self.gap_min, self.gap_max = arrival_gap_steps(cfg.arrival_min_s / scale, cfg.arrival_max_s / scale, cfg.step_s)
        # demand over what the routes, merges and crossings pass, one TrafficWarning a line (sim/capacity.py)
        self.capacity_report = report_capacity(self.sectors, cfg, hi, self.dynamics.tas_init)
        self.num_envs, self.m, self.k = num_envs, cfg.aircraft, cfg.max_intruders
        self.episodes_started = 0  # with the env seed, names an episode to replay (failure messages)
        # Every aircraft flies at >= the envelope's minimum speed, so an episode ends within this many steps.
        longest = float(self.sectors.length.max())
        longest_gap = self.gap_max if self.traffic is None else math.ceil(self.gap_max / lo)  # the sparsest episode's
        self.max_steps = longest_gap * cfg.aircraft + math.ceil(longest * 3600 / self.dynamics.tas_min / cfg.step_s) + 2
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
        self._streams_max = int(self.sectors.num_streams.max())  # arrival streams (resets.py _draw_traffic)
        self._fresh_width = next((w for w in WIDTHS if self._routes_max <= w < self.m), self.m)
        # auto: compiling pays off for batches (>= 16 episodes in this process), not for one episode.
        compile_ = self.sim.compilable and (cfg.compile is True or (cfg.compile == "auto" and num_envs >= 16))
        self.compiled = compile_
        if compile_ and num_envs >= RETAIN_MIN_ENVS:
            retain_freed_memory()
        self._step_fn = compiled(self._step_tensors, compile_)
        self._observe_fn = compiled(self._observe_tensors, compile_)
        self._observe_some_fn = compiled(self._observe_tensors, compile_, dynamic=True)
        self._closest_fn = compiled(self._closest_tensors, compile_)
        self._closest_some_fn = compiled(self._closest_tensors, compile_, dynamic=True)
        self.set_seed(seed)

    # ----- specs and state ---------------------------------------------------------------------------------
    def _make_specs(self):
        specs = layout.make_specs(self.num_envs, self.m, self.k, self.device, self.sim.stat_keys, self.cfg.features,
                                  A.enabled(self.cfg))
        A.add_specs(self.cfg, specs)  # the advisory levers' keys, when one is on
        for name, spec in specs.items():
            setattr(self, name, spec)

    def _empty_state(self, n: int | None = None) -> TensorDict:
        """The whole simulator state as one TensorDict [E] (or [n]), all zero (layout.empty_state)."""
        return layout.empty_state(self.num_envs if n is None else n, self.m, self.device)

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
        for k in layout.METRIC_STATE + layout.ADVISORY_STATE:  # a state saved before them: their empty values
            if k not in state.keys():
                state.set(k, want[k])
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

    def _width(self, active: torch.Tensor) -> int:
        """The compacted width of the step's graphs (active_width); sync_free: always M (no host read)."""
        return self.m if self.sync_free else active_width(active)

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
        flags_in(new, STEP_FLAGS[:4])
        flags_in(x, STEP_FLAGS[4:])
        for k, v in new.items():  # the graph's fresh tensors, of the state's shapes: no validation needed
            st._set_str(k, v, inplace=False, validated=True, non_blocking=False)
        self.sim.update(st, x["left_now"], x["entering"])
        # A second graph: inside one, the compiler recomputes the per-aircraft motion inside the pairwise loops.
        w = self._width(new["entered"] & ~new["left"])
        o = flags_in(self._observe_fn({**tensors, **new}, x["done"], x["truncated"], self._all, w), OBS_FLAGS)
        st._set_str("intruder_overflow", o["overflow"], inplace=False, validated=True, non_blocking=False)
        obs, out = self._finish(o, x["reward"])
        self._obs, self._obs_of = obs, self._fingerprint()
        self._obs_closest, self._over_env = self._selection
        return out

    def _step_tensors(self, st: dict, action: torch.Tensor, w: int):
        """One decision step of every episode, tensors in and out (a graph the env compiles): the simulator
        flies, then separation (over the active aircraft, compacted to width w), reward, LOS, departures and
        arrivals."""
        active = st["entered"] & ~st["left"]
        activef = active.to(torch.float32)
        action, adv, target = A.advise(self.cfg, self.dynamics, st, action, active)  # the levers; off: as given
        flown = (self.sim.advance(st, action, active) if target is None  # target speeds: env.advisory=clearance
                 else self.sim.advance(st, action, active, target))
        new, extra = P.step(self.sectors, self.cfg, self.max_steps, st, action, active, activef, flown, w,
                            self.dynamics.tas_init, getattr(self.sim, "closest_nm", None))  # BlueSky's 1 s LOS check
        return flags_out({**new, **adv}), flags_out(extra)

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
        flags_in(o, OBS_FLAGS)
        if update:
            st.set("intruder_overflow", o["overflow"])
        return self._finish(o)[0]

    def _observe_tensors(self, st: dict, episode_done, truncated, count_overflow, w: int):
        """Intruder selection (in slot order; over the active aircraft compacted to width w), features, done
        flags and statistics of the state `st` [n]; "any_over": some ownship has more than K candidates (then
        the caller selects by distance)."""
        cfg, k = self.cfg, self.k
        active, activef, pos = P.traffic(st)
        route, s = st["route"], st["s"]
        if cfg.selection.same_route_max is None and w < self.m:  # few aircraft active: pairs of those only
            own, intruders, maskf, count = encode_compact(self.sectors, route, s, st["v"], st["acc"], pos, activef,
                                                          cfg.selection, k, cfg.los_nm, w, cfg.features)
        else:  # all slots (the authors' same-route cap ranks by distance: on all slots, as it always did, for ties)
            q, dist, own_dx, int_dx, count = qualify(self.sectors, route, s, pos, activef, cfg.selection)
            own, intruders, maskf, _ = encode(self.sectors, route, s, st["v"], st["acc"], activef, q, dist, own_dx,
                                              int_dx, k, False, cfg.los_nm, cfg.features, pos)
        own = A.with_features(cfg, own, st, activef)  # a lever on: the advisory state's 3 columns appended
        overflow, over = P.intruder_overflow(st, count, k, count_overflow)  # count_overflow: new observations
        return flags_out(dict(
            observation=own, intruders=intruders, intruder_maskf=maskf, mask=active, position=pos,
            **P.done_flags(st["left"], episode_done, truncated), **P.episode_stats(st, overflow),
            overflow=overflow, over_env=over.any(-1), any_over=over.any(), **A.observed(cfg, st),
        ))

    def _closest_tensors(self, st: dict):
        """The closest-K selection (the rare steps where some ownship of the batch has more than K candidates):
        intruders [n, M, K, 7] and their mask."""
        cfg = self.cfg
        active, activef, pos = P.traffic(st)
        route, s = st["route"], st["s"]
        q, dist, own_dx, int_dx, _ = qualify(self.sectors, route, s, pos, activef, cfg.selection)
        _, intruders, maskf, _ = encode(self.sectors, route, s, st["v"], st["acc"], activef, q, dist, own_dx, int_dx,
                                        self.k, True, cfg.los_nm, cfg.features, pos)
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
        """The observation [n] (and the step output, with the reward) as TensorDicts (layout.output)."""
        bs1 = self._bs1 if n == self.num_envs else torch.Size([n])
        bs2 = self._bs2 if n == self.num_envs else torch.Size([n, self.m])
        return layout.output(o, sim_stats, bs1, bs2, self.device, reward)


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
