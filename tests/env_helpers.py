"""Shared pieces of the environment tests (tests/test_env*.py): shrunk episodes, action builders, a state
recorder, a random-policy rollout with partial resets, and the brute-force references (paper reward, minimum
distance of two linear motions) that the environment is checked against."""

from __future__ import annotations

import numpy as np
import torch
import yaml
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from atc_torchrl import make_env

SHORT = dict(arrival_min_s=36.0, arrival_max_s=60.0)  # 3..5-step gaps: short, crowded episodes
DEC, HOLD, ACC = 0, 1, 2
PSI, ALPHA, DELTA, LOS_NM, RADIUS_NM = 0.001, 0.1, 0.05, 3.0, 10.0  # the paper's constants


def action_td(env, values):
    e, m = env.num_envs, env.m
    return TensorDict({"agents": TensorDict({"action": values.to(env.device)}, [e, m])}, [e], device=env.device)


def hold(env):
    return action_td(env, torch.full((env.num_envs, env.m), HOLD, dtype=torch.long))


class Recorder:
    """Wraps env._step to snapshot the simulator state just before and just after every step."""

    def __init__(self, env):
        self.before, self.after = [], []
        inner = env._step

        def _step(td):
            self.before.append(env.state.clone())
            out = inner(td)
            self.after.append(env.state.clone())
            return out

        env._step = _step

    def stacked(self):
        return torch.stack(self.before, 1), torch.stack(self.after, 1)  # [E, T]


def record(case="B", steps=300, seed=0, num_envs=3, aircraft=6, **kw):
    """A random-policy run of `steps` steps with partial resets inside the batch (step, step_mdp, maybe_reset:
    what step_and_maybe_reset does), every step's data cloned at once; returns (env, td [E, T], before, after).

    Cloned at once rather than through env.rollout: see test_step_output_does_not_alias_the_state.
    """
    env = make_env(case, num_envs=num_envs, aircraft=aircraft, seed=seed, **SHORT, **kw)
    rec = Recorder(env)
    g = torch.Generator().manual_seed(seed)
    td, data = env.reset().clone(), []
    for _ in range(steps):
        td.update(action_td(env, torch.randint(0, 3, (num_envs, aircraft), generator=g)))
        full = env.step(td).clone()
        data.append(full)
        nxt = step_mdp(full, reward_keys=env.reward_keys, done_keys=env.done_keys, action_keys=env.action_keys)
        td = env.maybe_reset(nxt).clone()
    before, after = rec.stacked()
    return env, torch.stack(data, 1), before, after


def paper_reward(d):
    """R(s) of the paper with d normalised by 10 nm (case_studies.md, "Reward")."""
    d = np.asarray(d, dtype=np.float64)
    return np.where(d < LOS_NM, -1.0, np.where(d < RADIUS_NM, -ALPHA + DELTA * d / RADIUS_NM, 0.0))


def brute_min_distance(p0, p1):
    """Minimum distance of every pair over a step, each aircraft moving linearly p0 -> p1 (float64).

    Samples 201 instants (endpoints included), then re-samples 201 instants around the best one (the
    distance of two linear motions is convex in time, so the minimum lies in that bracket).
    p0, p1: [..., M, 2] -> [..., M, M]
    """
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    lam = np.linspace(0.0, 1.0, 201)

    def dist_at(lmb):  # lmb [..., M, M, S]
        a = p0[..., :, None, None, :] + lmb[..., None] * (p1 - p0)[..., :, None, None, :]
        b = p0[..., None, :, None, :] + lmb[..., None] * (p1 - p0)[..., None, :, None, :]
        return np.linalg.norm(a - b, axis=-1)

    shape = p0.shape[:-1] + (p0.shape[-2],)
    coarse = dist_at(np.broadcast_to(lam, shape + lam.shape))
    i = coarse.argmin(-1)
    lo, hi = lam[np.maximum(i - 1, 0)], lam[np.minimum(i + 1, lam.size - 1)]
    fine = dist_at(lo[..., None] + (hi - lo)[..., None] * lam)
    return np.minimum(coarse.min(-1), fine.min(-1))


def episodes(done_row):
    """(start, end) step indices (end inclusive) of the finished episodes of one env's rollout row."""
    out, start = [], 0
    for t in done_row.nonzero().squeeze(-1).tolist():
        out.append((start, t))
        start = t + 1
    return out


def write_sector(tmp_path, routes, name="sector.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"routes": [{"name": f"R{i}", "waypoints": w} for i, w in enumerate(routes)]}))
    return str(path)
