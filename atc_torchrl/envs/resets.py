"""The env's three reset paths: all episodes anew, some by index (their rows re-observed alone), some by mask.

A mixin of ATCEnv (atc_env.py), whose state, observation graphs and bookkeeping (_obs, _obs_of, _over_env)
these methods read and update; kept apart so that the env class holds the step and the observation.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from atc_torchrl.envs.compiled import OBS_FLAGS, flags_in
from atc_torchrl.envs.layout import STATE_KEYS
from atc_torchrl.envs.separation import active_width
from atc_torchrl.sim.scenario import draw_arrivals, draw_branches


class EpisodeResets:
    """Episode starts and restarts for ATCEnv: `_reset_episodes` (TorchRL's _reset), `maybe_reset`."""

    def _new_episodes(self, n: int) -> TensorDict:
        """n fresh episodes drawn from the env's generator: sector, arrivals and routes; the first wave placed."""
        st = self._empty_state(n)
        ns = self.sectors.num_routes.shape[0]
        sector = torch.randint(0, ns, (n,), generator=self.rng, device=self.device)
        arrival, local = self._draw_traffic(sector)
        st["sector"] = sector
        st["arrival"] = arrival
        st["route"] = self.sectors.route_offset[sector].unsqueeze(-1) + local
        st["v"] = torch.full_like(st["v"], self.dynamics.tas_init)
        st["entered"] = arrival == 0
        st["pos"] = self.sectors.locate(st["route"], st["s"]) * st["entered"].unsqueeze(-1)
        return st

    def _draw_traffic(self, sector: torch.Tensor):
        """Arrival steps and local routes [n, M] of episodes of `sector` [n]: arrivals per stream, each arrival of
        a diverging stream on a branch drawn uniformly. With no diverge in the set a stream is a route: the
        draws, and so the episodes, of one stream per route."""
        sec = self.sectors
        if not sec.has_diverge:
            return draw_arrivals(sec.num_routes[sector], self.m, self.gap_min, self.gap_max, self.rng,
                                 self._routes_max, self.traffic)
        arrival, stream = draw_arrivals(sec.num_streams[sector], self.m, self.gap_min, self.gap_max, self.rng,
                                        self._streams_max, self.traffic)
        return arrival, draw_branches(stream, sec.stream_routes[sector], sec.stream_branches[sector], self.rng)

    def _reset_episodes(self, tensordict):
        """All episodes anew (no `_reset`, or the first reset), the restored ones (load_state_dict), or those
        `_reset` marks: by mask when sync_free, else by index."""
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
        o = flags_in(self._observe_fn({k: fresh.get(k) for k in STATE_KEYS}, not_done, not_done, reset,
                                       self._fresh_width), OBS_FLAGS)
        self.state.set("intruder_overflow", torch.where(reset, o["overflow"], self.state.get("intruder_overflow")))
        self._obs = self._obs.apply(where, self._tds(o, self._sim_stats(), e)[0])
        self._obs_of = self._fingerprint()
        self._over_env = torch.where(reset, o["over_env"], self._over_env)
        return self._obs

    def _observe_restarted(self, idx, keep, fresh):
        """The reset observation when only episodes `idx` (drawn as `fresh`) are new: theirs is computed, the
        others' rows are the last observation's. None when the batch's selection rule changes (-> observe all)."""
        n = idx.numel()
        sub = {k: fresh.get(k) for k in STATE_KEYS}
        done, truncated = (torch.zeros(n, 1, dtype=torch.bool, device=self.device) for _ in range(2))
        o = self._observe_some_fn(sub, done, truncated, torch.ones(n, dtype=torch.bool, device=self.device),
                                  active_width(sub["entered"] & ~sub["left"]))
        flags_in(o, OBS_FLAGS)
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
