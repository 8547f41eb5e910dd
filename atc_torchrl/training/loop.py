"""The training run: collect, GAE, PPO epochs, log, checkpoint; resumable. Called by train.py with the
Hydra config as a plain dict."""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from atc_torchrl.errors import ConfigError, WorkerFailure
from atc_torchrl.models import make_actor_critic
from atc_torchrl.training.checkpoint import load_checkpoint, load_model_weights, save_checkpoint
from atc_torchrl.training.collect import make_collector
from atc_torchrl.training.episodes import EpisodeTracker
from atc_torchrl.training.loggers import make_loggers
from atc_torchrl.training.ppo import add_advantages, make_loss, ppo_update, valid_entries
from atc_torchrl.utils.seeding import derive_seed

log = logging.getLogger("atc_torchrl")


class Namespace(dict):
    """cfg.algo.lr access over a plain dict."""

    def __getattr__(self, k):
        try:
            v = self[k]
        except KeyError:
            raise AttributeError(k) from None
        return Namespace(v) if isinstance(v, dict) else v


def resolve_env_cfg(env: dict, envs_per_worker: int) -> dict:
    env = dict(env)
    if env.get("compile", "auto") == "auto":  # compiling pays off for batches, not for one episode a process
        env["compile"] = envs_per_worker >= 16
    return env


def build(cfg: dict):
    """Model, loss and optimiser from the config."""
    model = dict(cfg["model"])
    actor, critic = make_actor_critic(model.pop("name"), **model)
    loss = make_loss(actor, critic, Namespace(cfg["algo"]))
    optim = torch.optim.Adam(loss.parameters(), lr=cfg["algo"]["lr"])
    return actor, critic, loss, optim


def train(cfg: dict, run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    c = Namespace(cfg)
    torch.set_num_threads(int(c.threads))
    torch.manual_seed(derive_seed(c.seed, "torch"))
    workers = int(c.collector.workers)
    if workers < 0:
        raise ConfigError(f"collector.workers = {workers}: must be >= 0 (0 = collect in this process)")
    epw = c.collector.envs_per_worker or max(1, math.ceil(c.collector.parallel_episodes / max(workers, 1)))
    env_cfg = resolve_env_cfg(cfg["env"], epw)
    bluesky = env_cfg.get("backend", "vector") == "bluesky"
    if bluesky and epw != 1:
        raise ConfigError(
            f"env.backend=bluesky flies one episode per process, but collector.workers={workers} with "
            f"collector.parallel_episodes={c.collector.parallel_episodes} puts {epw} in each: set "
            f"collector.workers={c.collector.parallel_episodes} (or collector.parallel_episodes=1 with workers=0)"
        )
    actor, critic, loss, optim = build(cfg)
    body = actor.module[0]
    tracker = EpisodeTracker(int(env_cfg["aircraft"]), int(c.convergence.window))
    counters = {"iteration": 0, "frames": 0, "agent_steps": 0, "wall_s": 0.0}
    gen = torch.Generator().manual_seed(derive_seed(c.seed, "minibatches"))

    resume = load_checkpoint(c.resume) if c.get("resume") else None
    if resume is not None:
        load_model_weights(loss, resume["loss"], c.resume)
        optim.load_state_dict(resume["optim"])
        counters.update({k: type(counters[k])(v) for k, v in resume["counters"].items()})
        tracker.load_state_dict(resume["tracker"])
        gen.set_state(resume["rng"]["minibatches"])
        log.info("resumed from %s at iteration %d (%d episodes)", c.resume, counters["iteration"], tracker.episodes)
    elif c.get("init_from"):
        init = load_checkpoint(c.init_from)
        load_model_weights(loss, init["loss"], c.init_from)
        log.info("initialised the network from %s", c.init_from)

    steps = int(c.collector.steps)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    failure_file = run_dir / "worker_failure.txt"
    failure_file.unlink(missing_ok=True)
    os.environ[WorkerFailure.FILE_VAR] = str(failure_file)  # spawned workers inherit it
    collector, env = make_collector(env_cfg, actor, workers, epw, steps, c.seed)
    if bluesky:
        env = None  # BlueSky's traffic is not tensors: resumed runs start fresh episodes, like worker processes
    if resume is not None:
        torch.set_rng_state(resume["rng"]["torch"])  # after building: construction may draw random numbers
        if env is not None and "env" in resume:
            restore_env(env, collector, resume["env"])
            log.info("in-process simulator state restored: the run continues the same episodes")
        else:
            log.info("worker processes start fresh episodes on resume (their simulator state is not saved)")

    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    loggers = make_loggers(cfg["logger"], run_dir, run_dir.name)
    loggers.log_hparams(cfg)

    budget = c.train
    best = -math.inf
    bar = tqdm(total=budget.episodes, initial=min(tracker.episodes, budget.episodes or 0), desc="episodes",
               unit="ep", dynamic_ncols=True, mininterval=2.0)
    t_start = time.perf_counter() - counters["wall_s"]
    t_iter = time.perf_counter()
    try:
        for batch in _batches(collector, failure_file):
            t_collected = time.perf_counter()
            batch = batch.reshape(-1, batch.shape[-1])  # [W * E, T]
            new = tracker.add(batch)
            mask = batch.get(("agents", "mask"))
            agent_steps = int(mask.sum())
            actions = batch.get(("agents", "action"))[mask]
            add_advantages(batch, body, c.algo.gamma, c.algo.gae_lambda)
            metrics = ppo_update(loss, optim, valid_entries(batch), c.algo, gen)
            collector.update_policy_weights_()
            now = time.perf_counter()
            metrics.update(collect_s=t_collected - t_iter, update_s=now - t_collected)
            counters["iteration"] += 1
            counters["frames"] += batch.numel()
            counters["agent_steps"] += agent_steps
            counters["wall_s"] = now - t_start
            dt, t_iter = now - t_iter, now
            metrics.update(
                episodes=tracker.episodes,
                score_mean=tracker.recent("score", new) if new else float("nan"),
                score_rolling=tracker.rolling(),
                los_per_episode=tracker.recent("los_aircraft", new) if new else float("nan"),
                non_hold_fraction=float((actions != 1).float().mean()) if actions.numel() else 0.0,
                agent_steps_per_s=agent_steps / dt,
                episodes_per_s=(batch.numel() / dt) / max(1.0, _mean_episode_steps(tracker)),
            )
            loggers.log_scalars({k: v for k, v in metrics.items() if not _isnan(v)}, step=counters["iteration"])
            bar.update(new)
            bar.set_postfix(rolling=f"{tracker.rolling():.2f}", it=counters["iteration"], refresh=False)

            every = int(c.checkpoint.every)
            save_last = every > 0 and counters["iteration"] % every == 0
            save_best = tracker.episodes >= c.convergence.window and tracker.rolling() > best
            if save_last or save_best:  # the payload copies the whole simulator state: build it only to save
                state = checkpoint_payload(cfg, loss, optim, counters, tracker, gen, env)
                if save_last:
                    save_checkpoint(run_dir / "checkpoints" / "last.pt", state)
                if save_best:
                    best = tracker.rolling()
                    save_checkpoint(run_dir / "checkpoints" / "best.pt", state)
            if _should_stop(c, tracker, counters):
                break
    finally:
        bar.close()
        collector.shutdown()
    save_checkpoint(run_dir / "checkpoints" / "last.pt", checkpoint_payload(cfg, loss, optim, counters, tracker, gen, env))
    if tracker.episodes:
        from atc_torchrl.evaluation.plots import learning_curve

        learning_curve(tracker.stats["score"], tracker.aircraft, run_dir / "learning_curve.png", tracker.window,
                       tracker.converged_at, f"{cfg['model']['name']} on case {env_cfg['case']}")
    evaluation = None
    if budget.get("eval_episodes"):  # greedy, on the evaluation seed stream (never used in training)
        from atc_torchrl.evaluation.evaluate import evaluate_policy
        from atc_torchrl.evaluation.rollout import LogitsPolicy

        n = int(budget.eval_episodes)
        evaluation, _ = evaluate_policy(LogitsPolicy(body.module), env_cfg, n, num_envs=min(50, n), seed=c.seed)
        log.info("evaluation over %d fresh episodes (greedy): %.3f +- %.3f", n, evaluation["score_mean"],
                 evaluation["score_std"])
        loggers.log_scalars({"eval_score_mean": evaluation["score_mean"]}, step=counters["iteration"])
    loggers.close()
    return {
        "eval": evaluation,
        "case": env_cfg["case"],
        "model": cfg["model"]["name"],
        "episodes": tracker.episodes,
        "iterations": counters["iteration"],
        "score_rolling": round(tracker.rolling(), 4),
        "converged_at_episode": tracker.converged_at,
        "wall_s": round(counters["wall_s"], 1),
        "episodes_per_s": round(tracker.episodes / max(counters["wall_s"], 1e-9), 3),
        "agent_steps_per_s": round(counters["agent_steps"] / max(counters["wall_s"], 1e-9)),
        "run_dir": str(run_dir),
        "checkpoint": str(run_dir / "checkpoints" / "last.pt"),
    }


def _batches(collector, failure_file: Path):
    """The collector's batches; a worker that died is raised as its own message (episode, seed, cause)."""
    it = iter(collector)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except RuntimeError as exc:
            if failure_file.is_file():
                raise WorkerFailure(f"collection failed: {failure_file.read_text().strip()}") from exc
            raise
        yield batch


def _isnan(v) -> bool:
    return isinstance(v, float) and math.isnan(v)


def _mean_episode_steps(tracker: EpisodeTracker) -> float:
    steps = tracker.stats["steps"][-50:]
    return sum(steps) / len(steps) if steps else float("inf")


def _should_stop(c, tracker: EpisodeTracker, counters: dict) -> bool:
    b = c.train
    if b.get("episodes") and tracker.episodes >= b.episodes:
        return True
    if b.get("iterations") and counters["iteration"] >= b.iterations:
        return True
    if b.get("minutes") and counters["wall_s"] >= 60 * b.minutes:
        return True
    return bool(c.convergence.stop and tracker.converged_at is not None)


def checkpoint_payload(cfg, loss, optim, counters, tracker, gen, env) -> dict:
    payload = {
        "config": yaml.safe_dump(cfg, sort_keys=False),
        "loss": loss.state_dict(),
        "optim": optim.state_dict(),
        "counters": dict(counters),
        "tracker": tracker.state_dict(),
        "rng": {"torch": torch.get_rng_state(), "minibatches": gen.get_state()},
    }
    if env is not None:  # in-process: the simulator is tensors, so a resumed run continues the same episodes
        payload["env"] = {
            "state": env.state.to_dict(),
            "obs": env._obs.to_dict(),
            "rng": env.rng.get_state(),
        }
    return payload


def restore_env(env, collector, saved: dict):
    from tensordict import TensorDict

    env.state = TensorDict(saved["state"], batch_size=env.batch_size, device=env.device)
    env._obs = TensorDict(saved["obs"], device=env.device).auto_batch_size_(batch_dims=2)
    env._obs.batch_size = env.batch_size
    env.rng.set_state(saved["rng"])
    # torchrl's Collector keeps the current observation in `_carrier` (reset at construction): replace it.
    collector._carrier.update(env._obs.clone())
