"""The same environment with BlueSky flying the traffic (env.backend = bluesky).

Only the motion differs from the fast backend: every decision step sends each active aircraft a BlueSky SPD
command (decelerate / accelerate: the target CAS; hold: its current CAS, as in the authors' code), lets
BlueSky fly step_s seconds with its own performance model and LNAV, and reads the traffic back as the state
(route, distance flown, TAS, acceleration, position). The observation, intruder selection, reward, LOS and
statistics are then the fast backend's code on that state. BlueSky's own conflict detection, with a zone of
env.los_nm, referees the episode beside the project's count (stats "bluesky_los_pairs/aircraft").

The Python loop over aircraft here is BlueSky's interface (one stack command per aircraft), not ours.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torchrl.data import Unbounded

from atc_torchrl.airspace.geo import aeqd_forward
from atc_torchrl.envs.atc_env import ATCEnv
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, report_failure
from atc_torchrl.sim.bluesky import BlueSkyError, BlueSkySim
from atc_torchrl.sim.scenario_file import advisories, creation, departures

# Dynamics constants that are commands, not performance: the rest (rates, envelope) is BlueSky's own model.
COMMANDED = ("altitude_ft", "cas_init_kt", "cas_decel_target_kt", "cas_accel_target_kt")
REFEREE_KEYS = ("bluesky_los_pairs", "bluesky_los_aircraft")


class BlueSkyEnv(ATCEnv):
    def __init__(self, cfg: EnvConfig, num_envs: int = 1, seed: int = 0, device="cpu"):
        if num_envs != 1:
            raise ConfigError(
                f"num_envs = {num_envs}: env.backend = 'bluesky' flies one episode per process (BlueSky is one "
                "simulator per process); use num_envs=1 and parallel worker processes (collector.workers)"
            )
        performance_fields = sorted(set(cfg.dynamics) - set(COMMANDED))
        if performance_fields:
            raise ConfigError(
                f"env.dynamics overrides {performance_fields}: with env.backend = 'bluesky' rates and envelope "
                f"come from BlueSky's {cfg.performance} model; only {list(COMMANDED)} can be set"
            )
        self.sim = BlueSkySim(cfg.performance, cfg.bluesky.dt_s, cfg.los_nm, cfg.bluesky.workdir)
        self.episode = -1  # episodes begun - 1: with the env seed, it names an episode to replay
        super().__init__(replace(cfg, compile=False), num_envs=1, seed=seed, device=device)
        self._motion = self._motion_bluesky
        self.sector = self.sectors.sectors[0]

    def _make_specs(self):
        super()._make_specs()
        stats = self.observation_spec["stats"]
        for key in REFEREE_KEYS:
            stats[key] = Unbounded((1,), dtype=torch.int64, device=self.device)

    def _set_seed(self, seed):
        super()._set_seed(seed)
        self.seed_value = int(seed or 0)

    # ----- failures name the episode ---------------------------------------------------------------------
    def _failure(self, exc: Exception) -> BlueSkyError:
        t = int(self.state["t"][0])
        msg = (f"BlueSky backend failed in episode {self.episode} (env seed {self.seed_value}, case "
               f"{self.cfg.case}, sector {self.sector.name}, step {t}): {type(exc).__name__}: {exc}")
        report_failure(msg)  # in a collector worker: the learner reads it and raises it (no hang, no guessing)
        return BlueSkyError(msg)

    def _step(self, tensordict):
        try:
            return super()._step(tensordict)
        except Exception as exc:
            raise self._failure(exc) from exc

    def _reset(self, tensordict=None, **kwargs):
        try:
            return super()._reset(tensordict, **kwargs)
        except ConfigError:
            raise
        except Exception as exc:
            raise self._failure(exc) from exc

    # ----- backend hooks ---------------------------------------------------------------------------------
    def _begin_episodes(self, idx):
        """E = 1: a new episode replaces the old one; BlueSky keeps running, only the traffic is cleared."""
        self.episode += 1
        self.sector = self.sectors.sectors[int(self.state["sector"][0])]
        self.sim.clear()
        self._create(self.state["entered"][0])

    def _sync(self, left_now, entering):
        gone = left_now[0].nonzero().squeeze(-1).tolist()
        if gone:
            self.sim.run(departures(self, gone))
        self._create(entering[0])

    def _create(self, slots: torch.Tensor):
        cmds = creation(self, slots.nonzero().squeeze(-1).tolist())
        if cmds:
            self.sim.run(cmds)

    def _motion_bluesky(self, s, v, route, pos, action, activef, los_pairs):
        slots = (activef[0] > 0).nonzero().squeeze(-1)
        ids = [self.acids[k] for k in slots.tolist()]
        if ids:
            cas_now = self.sim.read(ids)["cas"].tolist()
            self.sim.run(advisories(self, slots.tolist(), action[0, slots].tolist(), cas_now))
        self.sim.advance(self.cfg.step_s)
        s1, v1, acc1, p1 = s.clone(), v.clone(), torch.zeros_like(v), pos.clone()
        if ids:
            r = self.sim.read(ids)
            xy = torch.as_tensor(aeqd_forward(r["lat"], r["lon"], self.sector.center), dtype=torch.float32)
            s1[0, slots] = self.sectors.project(route[0, slots], xy)
            v1[0, slots] = torch.as_tensor(r["tas"], dtype=torch.float32)
            acc1[0, slots] = torch.as_tensor(r["acc"], dtype=torch.float32)
            p1[0, slots] = xy
        return (s1, v1, acc1, p1) + self._separation(pos, p1, activef, los_pairs)

    def _observe(self, episode_done, truncated=None, count_overflow=True):
        out = super()._observe(episode_done, truncated, count_overflow)
        pairs = self.sim.referee_pairs
        out["stats", "bluesky_los_pairs"] = torch.tensor([len(pairs)], device=self.device)
        out["stats", "bluesky_los_aircraft"] = torch.tensor([len(set().union(*pairs))], device=self.device)
        return out
