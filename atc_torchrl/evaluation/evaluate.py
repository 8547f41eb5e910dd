"""Evaluate any policy on fresh episodes: the library function behind the evaluation CLI and training's
final evaluation. `python -m atc_torchrl evaluate` (atc_torchrl/commands/evaluate.py) is the command.

Episodes come from the seed stream derive_seed(seed, "eval"), which training never uses; with workers > 1
each worker process plays its own stream "eval/1", "eval/2", ... (BlueSky flies one episode per process).
Training's selection of best.pt plays the stream "select" the same way (`stream=`), so that the final
evaluation is not the episodes best.pt was chosen on. `evaluate_modes` plays a network greedily and sampled
on the same episodes (the same env seed; the first `num_envs` episodes are the same traffic, later ones are
drawn from the same stream in the order the episodes end).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path

import torch

from atc_torchrl.airspace import resolve_case

log = logging.getLogger("atc_torchrl")

MODES = ("greedy", "sampled")  # how a trained network acts: argmax of its logits, or actions sampled from them


# ----- the evaluation ----------------------------------------------------------------------------------------
def _play_shard(policy, cfg: dict, episodes: int, num_envs: int, seed: int, shard: int, device, progress,
                stream: str = "eval", desc: str = "eval", resume=None):
    """One process's share of an evaluation: shard 0 is the single-process evaluation's episode stream.
    resume: (file, identity) -> this shard's episodes are saved to and resumed from <file>[.<shard>]."""
    from atc_torchrl import make_env
    from atc_torchrl.evaluation.partial import PartialEvaluation, policy_generators
    from atc_torchrl.evaluation.rollout import play
    from atc_torchrl.utils.seeding import derive_seed

    if shard:  # worker processes: torch threads as the parent's, own action-sampling streams
        torch.set_num_threads(1)
        for g in policy_generators(policy):
            g.manual_seed(derive_seed(seed, f"{stream}/actions/{shard}"))
    env_seed = derive_seed(seed, stream if shard == 0 else f"{stream}/{shard}")
    env = make_env(num_envs=num_envs, seed=env_seed, device=device, **cfg)
    desc, position = (desc, None) if shard == 0 else (f"{desc} worker {shard}", shard - 1)  # a bar each
    partial = None
    if resume is not None and num_envs == 1:
        path, identity = resume
        path = Path(path) if shard == 0 else Path(f"{path}.{shard}")
        partial = PartialEvaluation(path, {**identity, "env": cfg, "episodes": episodes, "env_seed": env_seed,
                                           "stream": stream, "shard": shard}, env, policy)
    return play(env, policy, episodes, progress=progress, desc=desc, position=position, partial=partial), env_seed


def _play_sharded(policy, cfg, episodes, num_envs, seed, workers, device, progress, stream, desc, resume):
    """`workers` spawned processes (BlueSky is one simulator per process), the episodes split evenly."""
    import concurrent.futures as cf
    import multiprocessing as mp

    sizes = [episodes // workers + (w < episodes % workers) for w in range(workers)]
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_play_shard, policy, cfg, n, num_envs, seed, w + 1, device, progress, stream, desc,
                               resume)
                   for w, n in enumerate(sizes) if n]
        parts = []
        for f in futures:
            parts.append(f.result()[0])
            log.info("evaluation worker %d/%d done", len(parts), len(futures))
    raw = {k: sum((p[k] for p in parts), []) for k, v in parts[0].items()
           if isinstance(v, list) and k not in ("actions", "speed_manoeuvres")}
    raw["actions"] = [sum(p["actions"][i] for p in parts) for i in range(3)]
    raw["agent_steps"] = sum(p["agent_steps"] for p in parts)
    counted = [p["speed_manoeuvres"] for p in parts]  # None: a shard resumed from a partial saved before them
    raw["speed_manoeuvres"] = None if None in counted else sum(counted, [])
    raw["wall_s"] = max(time.perf_counter() - t0, *(p["wall_s"] for p in parts))  # resumed shards: their own
    return raw


def evaluate_policy(policy, env_cfg: dict, episodes: int, num_envs: int, seed: int, device="cpu",
                    progress: bool = True, workers: int = 1, stream: str = "eval",
                    desc: str | None = None, resume=None) -> tuple[dict, dict]:
    """Play `episodes` fresh episodes (env seed derive_seed(seed, stream)) -> (summary, raw play() result).

    Usable from training code too: pass any torchrl policy and the env config (EnvConfig or dict). workers > 1
    spreads the episodes over that many processes (their seed streams "<stream>/1", "<stream>/2", ...).
    `desc` names the progress bar (default: the stream). resume = (file, identity): an evaluation of one
    episode stream per process (BlueSky's) saves its episodes to `file` (worker w: `file`.w) after each one
    and goes on from there when started again with the same identity (evaluation/partial.py)."""
    from atc_torchrl.evaluation.metrics import commanded_by_bluesky, controller_metrics
    from atc_torchrl.evaluation.rollout import summarize

    cfg = env_cfg if isinstance(env_cfg, dict) else asdict(env_cfg)
    simulator = cfg.get("simulator", "vector")
    num_envs = 1 if simulator == "bluesky" else min(num_envs, episodes)  # BlueSky: one episode per process
    desc = desc or stream
    if workers > 1:
        raw = _play_sharded(policy, cfg, episodes, num_envs, seed, workers, device, progress, stream, desc, resume)
        env_seed = None
    else:
        raw, env_seed = _play_shard(policy, cfg, episodes, num_envs, seed, 0, device, progress, stream, desc,
                                    resume)
    summary = summarize(raw)
    n = max(len(raw["score"]), 1)
    aircraft = sum(raw["aircraft"]) or 1
    commanded = commanded_by_bluesky(cfg)  # MVP: BlueSky's own speed changes, the advisories are all hold
    summary.update(
        score_fraction=round(sum(raw["score"]) / aircraft, 4),
        **controller_metrics(raw, bluesky_commanded=commanded),
        speed_changes_from="bluesky commanded speeds" if commanded else "advisories",
        speed_changes_per_episode=round(sum(raw["bluesky_speed_changes" if commanded else "speed_changes"]) / n, 4),
        intruder_overflow_per_episode=round(sum(raw["intruder_overflow"]) / n, 4),
        episode_steps_mean=round(sum(raw["steps"]) / n, 2),
        action_counts={"decelerate": raw["actions"][0], "hold": raw["actions"][1], "accelerate": raw["actions"][2]},
        agent_steps=raw["agent_steps"],
        agent_steps_per_s=round(raw["agent_steps"] / max(raw["wall_s"], 1e-9)),
        wall_s=round(raw["wall_s"], 2),
        eval_seed=env_seed,
        num_envs=num_envs,
        workers=workers,
        compile=cfg.get("compile", "auto") is True or (cfg.get("compile", "auto") == "auto" and num_envs >= 16),
        simulator=simulator,
    )
    names = [sec.name for sec in resolve_case(cfg["case"])]
    if len(names) > 1:  # a mix (case D, a generated pool): each sector's episodes on their own
        summary["per_sector"] = {name: _sector_summary(raw, i, commanded) for i, name in enumerate(names)}
    if "bluesky_los_pairs" in raw:  # BlueSky's own conflict detection, 1 s checks with a los_nm zone
        summary.update(
            bluesky_cd_los_pairs_per_episode=round(sum(raw["bluesky_los_pairs"]) / n, 4),
            bluesky_cd_los_aircraft_per_episode=round(sum(raw["bluesky_los_aircraft"]) / n, 4),
        )
    if "bluesky_speed_changes" in raw:  # what BlueSky commanded, whatever the policy (MVP: the counts above)
        summary.update(bluesky_speed_changes_per_aircraft=round(sum(raw["bluesky_speed_changes"]) / aircraft, 4),
                       bluesky_speed_manoeuvres_per_aircraft=round(sum(raw["bluesky_speed_manoeuvres"]) / aircraft, 4))
    return summary, raw


def _sector_summary(raw: dict, sector: int, bluesky_commanded: bool = False) -> dict:
    """One sector's episodes of a mix: their score, LOS and every controller metric (evaluation/metrics.py)."""
    from atc_torchrl.evaluation.metrics import controller_metrics

    rows = [i for i, sec in enumerate(raw["sector"]) if sec == sector]
    score = torch.tensor([raw["score"][i] for i in rows], dtype=torch.float64)
    n = max(len(rows), 1)
    return {"episodes": len(rows), "score_mean": round(score.mean().item(), 4) if rows else None,
            "score_std": round(score.std().item(), 4) if len(rows) > 1 else 0.0,
            "los_aircraft_per_episode": round(sum(raw["los_aircraft"][i] for i in rows) / n, 4),
            **controller_metrics(raw, rows, bluesky_commanded)}


def mode_policy(net: torch.nn.Module, mode: str, seed: int, stream: str = "eval"):
    """The network as the policy of one mode (MODES); sampling draws from the stream "<stream>/actions"."""
    from atc_torchrl.evaluation.rollout import LogitsPolicy
    from atc_torchrl.utils.seeding import derive_seed

    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: one of {MODES}")
    return LogitsPolicy(net, greedy=mode == "greedy", seed=derive_seed(seed, f"{stream}/actions"))


def evaluate_modes(net: torch.nn.Module, env_cfg, episodes: int, num_envs: int, seed: int, modes=MODES,
                   stream: str = "eval", device="cpu", progress: bool = True, workers: int = 1) -> dict:
    """A network played in each of `modes` on the same fresh episodes (the env seed stream `stream`) ->
    {mode: (summary, raw)}. Each mode gets its own environment and policy, so a mode's result is the same
    whether it is played alone or beside the other (the comparison is paired)."""
    return {mode: evaluate_policy(mode_policy(net, mode, seed, stream), env_cfg, episodes, num_envs, seed, device,
                                  progress, workers, stream=stream, desc=f"{stream} {mode}")
            for mode in modes}
