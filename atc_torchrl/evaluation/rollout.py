"""Play whole episodes of any policy in a batched environment and gather the per-episode statistics."""

from __future__ import annotations

import logging
import re
import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm import tqdm

from atc_torchrl.models.baselines import ConstantPolicy  # noqa: F401 (the always-hold floor, imported from here too)
from atc_torchrl.sim.base import HOLD

log = logging.getLogger("atc_torchrl")
PROGRESS_S = 60.0  # without a progress bar: a line every PROGRESS_S seconds (long BlueSky evaluations)
PROGRESS_LINE = re.compile(r": \d+ / \d+ episodes, \d+ s$")  # the end of those lines (experiments pass them on)


@torch.no_grad()
def play(env, policy, episodes: int, progress: bool = True, desc: str = "episodes", position=None,
         partial=None) -> dict:
    """Run until `episodes` episodes have finished; episodes are ordered by the step they end at, ties by
    environment index (the paper's convention for rolling scores). Returns per-episode stats as lists,
    the action counts of active aircraft (decelerate, hold, accelerate), agent-steps and wall time.
    Also per episode, "speed_manoeuvres": runs of one non-hold advisory (decelerate for four steps, then hold,
    is one manoeuvre: the clearances a controller would give; the environment's speed_changes counts four),
    of the advisories flown (the env's ("agents", "prev_action") where an advisory lever is on: docs/advisories.md);
    None when resumed from a partial evaluation saved before they were counted.
    progress=False: no bar, a log line every PROGRESS_S seconds instead. partial: a PartialEvaluation
    (evaluation/partial.py; one episode stream only) saved after every finished episode and resumed from.
    """
    if partial is not None and env.batch_size[0] != 1:
        raise ValueError("a resumable evaluation plays one episode stream (num_envs=1)")
    saved = partial.load() if partial is not None else None  # restores the generators first: the same episodes
    if hasattr(policy, "bind_env"):  # a policy that reads the episodes in advance (the oracle)
        policy.bind_env(env)
    td = env.reset()
    # Every environment contributes the same number of episodes: keeping simply the first N to finish
    # would favour short episodes in the last round.
    quota = -(-episodes // env.batch_size[0])
    keys = list(td.get("stats").keys())  # STAT_KEYS, and the BlueSky backend's referee counts
    done_stats = {k: list(saved["stats"][k]) if saved else [] for k in keys}
    taken = torch.full((env.batch_size[0],), len(done_stats["score"]), dtype=torch.long)
    actions = torch.tensor(saved["actions"] if saved else [0, 0, 0], dtype=torch.long)
    agent_steps, before = (saved["agent_steps"], saved["wall_s"]) if saved else (0, 0.0)
    manoeuvres = saved.get("manoeuvres") if saved else []  # None: a partial saved before they were counted
    # Each slot's previous advisory, HOLD while the slot is empty (a slot holds one aircraft for an episode;
    # an environment that starts a new episode starts from HOLD everywhere).
    prev = torch.full_like(td.get(("agents", "mask")), HOLD, dtype=torch.long)
    runs = torch.zeros(env.batch_size[0], dtype=torch.long)  # each environment's manoeuvres this episode
    t0 = shown = time.perf_counter()
    bar = tqdm(total=episodes, initial=len(done_stats["score"]), desc=desc, disable=not progress, leave=False,
               mininterval=1.0, position=position)
    while len(done_stats["score"]) < episodes:  # (quota x envs >= episodes; the extra are cut below)
        td = policy(td)
        mask = td.get(("agents", "mask"))
        agent_steps += int(mask.sum())
        rng = env.rng.get_state() if partial is not None else None  # the draw of the episode after this one
        out, td = env.step_and_maybe_reset(td)
        # the advisories flown: the policy's, unless the env overrode some (env.advisory_min_interval_s)
        action = out.get(("next", "agents", "prev_action"), None)
        action = out.get(("agents", "action")) if action is None else action
        actions += torch.bincount(action[mask].flatten().cpu(), minlength=3)
        runs += (mask & (action != HOLD) & (action != prev)).sum(-1).cpu()
        prev = torch.where(mask, action, HOLD)
        ended = out.get(("next", "done")).squeeze(-1).cpu()
        done = ended & (taken < quota)
        taken += done
        if done.any():
            stats = out.get(("next", "stats"))[done]
            for k in keys:
                done_stats[k] += stats.get(k).tolist()
            if manoeuvres is not None:
                manoeuvres += runs[done].tolist()
            bar.update(int(done.sum()))
            if partial is not None:
                partial.save(done_stats, manoeuvres, actions, agent_steps, before + time.perf_counter() - t0, rng)
        runs[ended], prev[ended.to(prev.device)] = 0, HOLD
        if not progress and time.perf_counter() - shown >= PROGRESS_S:
            shown = time.perf_counter()
            log.info("%s: %d / %d episodes, %.0f s", desc, min(len(done_stats["score"]), episodes), episodes,
                     before + shown - t0)
    bar.close()
    wall = before + time.perf_counter() - t0
    return {
        **{k: v[:episodes] for k, v in done_stats.items()},
        "speed_manoeuvres": manoeuvres[:episodes] if manoeuvres is not None else None,
        "actions": actions.tolist(),
        "agent_steps": agent_steps,
        "wall_s": wall,
    }


def summarize(result: dict) -> dict:
    """Mean, std, median score and LOS per episode, the action distribution."""
    score = torch.tensor(result["score"], dtype=torch.float64)
    acts = torch.tensor(result["actions"], dtype=torch.float64)
    frac = (acts / acts.sum().clamp(min=1)).tolist()
    return {
        "episodes": len(result["score"]),
        "score_mean": round(score.mean().item(), 4),
        "score_std": round(score.std().item(), 4) if len(score) > 1 else 0.0,
        # the true median (mean of the two middle values for an even count): torch.median gives the lower one
        "score_median": score.quantile(0.5).item(),
        "los_aircraft_per_episode": round(sum(result["los_aircraft"]) / len(score), 4),
        "los_pairs_per_episode": round(sum(result["los_pairs"]) / len(score), 4),
        "action_fraction": {"decelerate": round(frac[0], 4), "hold": round(frac[1], 4), "accelerate": round(frac[2], 4)},
    }


class LogitsPolicy(TensorDictModuleBase):
    """A trained network as an evaluation policy: greedy (argmax of the logits) or sampled from them.

    `net` is the bare network (logits, value = net(observation, intruders, intruder_mask)). It runs on the
    active slots only, with the intruder padding cut to their largest real count (the env packs real
    intruders first and the networks treat the mask exactly, so this changes no output, only the work).
    Sampling uses its own CPU generator: a seed fixes the actions whatever else draws from torch's RNG.
    Greedy is computed here rather than through ExplorationType.DETERMINISTIC, which for
    torch.distributions.Categorical falls back to `mode` with a UserWarning on every call.
    """

    def __init__(self, net: torch.nn.Module, greedy: bool = True, seed: int | None = None):
        from atc_torchrl.models.policy import ActiveSlotsNet

        super().__init__()
        self.net = net if isinstance(net, ActiveSlotsNet) else ActiveSlotsNet(net)
        self.greedy = greedy
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else torch.Generator()
        self.in_keys = [("agents", k) for k in ("observation", "intruders", "intruder_mask", "mask")]
        self.out_keys = [("agents", "action")]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        logits, _ = self.net(*(td.get(k) for k in self.in_keys))  # empty slots: zeros (their action is ignored)
        if self.greedy:
            action = logits.argmax(-1)
        else:
            probs = torch.softmax(logits.float(), -1).reshape(-1, logits.shape[-1]).cpu()
            action = torch.multinomial(probs, 1, generator=self.generator).view(logits.shape[:-1]).to(logits.device)
        td.set(("agents", "action"), action)
        return td
