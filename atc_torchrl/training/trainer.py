"""The training run as named phases: collect, advantages, update, log, checkpoint, then evaluate at the end.

    Trainer(cfg, run_dir, hooks=[...]).run() -> result dict        (train.py: `train(cfg, run_dir)`)

Hooks see every phase start and end (`Hook`): the benchmark times the phases and counts the network's work
through them, and anything else that must watch the loop plugs in the same way, without patching it.

What the loop guarantees (it never loses good work):
- a non-finite loss, gradient or weight skips that optimiser step; `algo.max_bad_steps` in a row stop the
  run with one line (TrainingDiverged); non-finite weights are never saved;
- best.pt holds the weights that played the newest of the episodes its score averages (saved before the
  update that follows), ranked against the best score so far, which a resumed run carries on;
- SIGINT / SIGTERM end the current phase, save checkpoints/last.pt and raise Interrupted (exit 130 / 143);
- resume applies this run's hyperparameters to the restored optimiser, and continues the saved episodes
  only when the env config is unchanged (otherwise it starts fresh episodes, and says so);
- the run directory and its log (train.log) exist before any work starts.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import time
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from atc_torchrl.checkpoint import (
    checkpoint_config, load_checkpoint, load_model_weights, save_checkpoint,
)
from atc_torchrl.config import TrainConfig, to_train_config, typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, Interrupted, TrainingDiverged, WorkerFailure
from atc_torchrl.models import make_actor_critic
from atc_torchrl.training.collect import batches, make_collector, sync_weights
from atc_torchrl.training.episodes import EpisodeTracker
from atc_torchrl.training.loggers import make_loggers
from atc_torchrl.training.ppo import FiniteGuard, add_advantages, make_loss, ppo_update, valid_entries
from atc_torchrl.utils.seeding import derive_seed

log = logging.getLogger("atc_torchrl")

PHASES = ("collect", "advantages", "update", "log", "checkpoint", "evaluate")


class Hook:
    """Override what you need. `value` is the phase's result: the batch [W*E, T] (collect), the flat valid
    entries (advantages), the metrics dict (update, log), None (checkpoint), the summary (evaluate)."""

    def on_phase_start(self, trainer: "Trainer", phase: str):
        pass

    def on_phase_end(self, trainer: "Trainer", phase: str, value):
        pass


class StopSignals:
    """SIGINT / SIGTERM set a flag that the loop reads between phases; a second signal stops at once."""

    def __init__(self):
        self.signum: int | None = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread: no handlers, no graceful stop
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        log.info("%s received: stopping after this phase and saving checkpoints/last.pt (again: stop now)",
                 signal.Signals(signum).name)

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


class Trainer:
    def __init__(self, cfg, run_dir: str | Path, hooks=()):
        self.cfg: TrainConfig = to_train_config(cfg)
        self.run_dir = Path(run_dir)
        self.hooks = list(hooks)
        self.phase: str | None = None
        cfg = self.cfg
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)  # before any work: a bad folder fails now
        self._log_file = logging.FileHandler(self.run_dir / "train.log")  # the run's log, beside its results
        self._log_file.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%Y-%m-%d %H:%M:%S"))
        log.addHandler(self._log_file)
        self._log_level = log.level  # put back by close()
        if log.getEffectiveLevel() > logging.INFO:  # train() called with no logging set up (tests, notebooks):
            log.setLevel(logging.INFO)  # train.log still gets the run's lines
        self.loggers = None
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self):
        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(derive_seed(cfg.seed, "torch"))
        self.actor, critic = make_actor_critic(cfg.model.name, **cfg.model.net_kwargs())
        self.body = self.actor.module[0]
        self.loss = make_loss(self.actor, critic, cfg.algo)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.algo.lr)
        self.guard = FiniteGuard(cfg.algo.max_bad_steps)
        self.tracker = EpisodeTracker(cfg.env.aircraft, cfg.convergence.window)
        self.counters = {"iteration": 0, "frames": 0, "agent_steps": 0, "wall_s": 0.0, "best_score": -math.inf}
        self.gen = torch.Generator().manual_seed(derive_seed(cfg.seed, "minibatches"))
        self._best = None  # the weights to write as best.pt in the checkpoint phase
        self._signals: StopSignals | None = None  # while run() runs
        self.saved: dict[str, int] = {}  # checkpoint name -> the iteration it was saved at, in this run
        self.resumed = self._load_start()
        self.failure_file = self.run_dir / "worker_failure.txt"
        self.failure_file.unlink(missing_ok=True)
        os.environ[WorkerFailure.FILE_VAR] = str(self.failure_file)  # spawned workers inherit it
        c = cfg.collector
        self.collector, self.env = make_collector(cfg.env, self.actor, c.workers, c.envs_per_process, c.steps, cfg.seed)
        self._restore_episodes()
        (self.run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        self.loggers = make_loggers(cfg.logger, self.run_dir, self.run_dir.name)
        self.loggers.log_hparams(cfg.to_dict())

    # ----- start: resume or init_from ----------------------------------------------------------------------
    def _load_start(self) -> dict | None:
        cfg = self.cfg
        if cfg.init_from:
            init = load_checkpoint(cfg.init_from)
            load_model_weights(self.loss, init["loss"], cfg.init_from)
            log.info("initialised the network from %s", cfg.init_from)
        if not cfg.resume:
            return None
        ck = load_checkpoint(cfg.resume)
        saved = typed(EnvConfig, checkpoint_config(ck, cfg.resume)["env"])
        if saved.aircraft != cfg.env.aircraft:
            raise ConfigError(
                f"resume={cfg.resume}: that run trained with env.aircraft={saved.aircraft}, this one asks for "
                f"{cfg.env.aircraft}; its scores and convergence count that many aircraft. Resume with "
                f"env.aircraft={saved.aircraft}, or start a new run from its weights with init_from="
            )
        load_model_weights(self.loss, ck["loss"], cfg.resume)
        self.optim.load_state_dict(ck["optim"])
        for group in self.optim.param_groups:  # this run's hyperparameters, not the saved ones
            group["lr"] = cfg.algo.lr
        self.counters.update({k: type(self.counters[k])(v) for k, v in ck["counters"].items() if k in self.counters})
        self.tracker.load_state_dict(ck["tracker"])
        self.gen.set_state(ck["rng"]["minibatches"])
        torch.set_rng_state(ck["rng"]["torch"])
        log.info("resumed from %s at iteration %d (%d episodes, best rolling score %.3f)", cfg.resume,
                 self.counters["iteration"], self.tracker.episodes, self.counters["best_score"])
        ck["env_diff"] = sorted(k for k, v in vars(saved).items() if getattr(cfg.env, k) != v)
        return ck

    def _restore_episodes(self):
        ck = self.resumed
        if ck is None:
            return
        if self.env is None or "env" not in ck:
            log.info("resume starts fresh episodes (%s)", "the episodes ran in worker processes" if self.env is None
                     else "the checkpoint holds no episodes in flight")
        elif ck["env_diff"]:
            log.info("resume starts fresh episodes: the env config differs from the checkpoint's in %s",
                     ", ".join(f"env.{k}" for k in ck["env_diff"]))
        else:
            self.env.load_state_dict(ck["env"])
            self.collector.reset()  # the collector's first observation: the restored episodes
            log.info("the in-process simulator state is restored: the run continues the same episodes")
        torch.set_rng_state(ck["rng"]["torch"])  # after building: construction may draw random numbers

    # ----- phases --------------------------------------------------------------------------------------
    def _phase(self, name: str, fn, *args):
        self.phase = name
        for h in self.hooks:
            h.on_phase_start(self, name)
        value = fn(*args)
        for h in self.hooks:
            h.on_phase_end(self, name, value)
        self.phase = None
        return value

    def collect(self):
        """The next batch [W*E, T]; finished episodes recorded; best.pt candidate (pre-update weights)."""
        batch = next(self._batches, None)
        if batch is None:
            raise RuntimeError("the collector stopped yielding batches")
        batch = batch.reshape(-1, batch.shape[-1])
        self._new = self.tracker.add(batch)
        rolling = self.tracker.rolling()
        if self.tracker.episodes >= self.cfg.convergence.window and rolling > self.counters["best_score"]:
            self.counters["best_score"] = rolling
            self._best = {k: v.clone() for k, v in self.loss.state_dict().items()}  # these weights played them
        return batch

    def advantages(self, batch):
        add_advantages(batch, self.body, self.cfg.algo.gamma, self.cfg.algo.gae_lambda)
        return valid_entries(batch)

    def update(self, flat):
        metrics = ppo_update(self.loss, self.optim, flat, self.cfg.algo, self.gen, self.guard)
        if not (self._signals and self._signals.signum):  # stopping: no more batches, no weights to send
            sync_weights(self.collector, self.failure_file)  # a dead worker fails here, not hangs
        return metrics

    def log_metrics(self, metrics: dict, batch, dt: float):
        t, c = self.tracker, self.counters
        mask = batch.get(("agents", "mask"))
        actions = batch.get(("agents", "action"))[mask]
        agent_steps = int(mask.sum())
        c["iteration"] += 1
        c["frames"] += batch.numel()
        c["agent_steps"] += agent_steps
        metrics.update(
            episodes=t.episodes,
            score_rolling=t.rolling(),
            non_hold_fraction=float((actions != 1).float().mean()) if actions.numel() else 0.0,
            agent_steps_per_s=agent_steps / dt,
            episodes_per_s=(batch.numel() / dt) / max(1.0, t.mean_steps()),
        )
        if self._new:  # only iterations in which episodes ended have these
            metrics.update(score_mean=t.recent("score", self._new), los_per_episode=t.recent("los_aircraft", self._new))
        self.loggers.log_scalars(metrics, step=c["iteration"])  # non-finite values too: divergence must show
        return metrics

    def checkpoint(self, final: bool = False):
        every = self.cfg.checkpoint.every
        if self._best is not None:
            save_checkpoint(self.ckpt_dir / "best.pt", self.payload(weights=self._best, env=False))
            self.saved["best.pt"] = self.counters["iteration"]
            self._best = None
        if final or (every > 0 and self.counters["iteration"] % every == 0):
            save_checkpoint(self.ckpt_dir / "last.pt", self.payload())
            self.saved["last.pt"] = self.counters["iteration"]

    def kept(self) -> str:
        """What is on disk from this run, for the line that ends it."""
        if not self.saved:
            return f"no checkpoint was written yet in {self.ckpt_dir}"
        return "kept: " + ", ".join(f"{self.ckpt_dir / k} (iteration {i})" for k, i in sorted(self.saved.items()))

    def evaluate(self):
        """Greedy, on the evaluation seed stream (never used in training)."""
        from atc_torchrl.evaluation.evaluate import evaluate_policy
        from atc_torchrl.evaluation.rollout import LogitsPolicy

        n = self.cfg.train.eval_episodes
        summary, _ = evaluate_policy(LogitsPolicy(self.body.module), self.cfg.env, n, num_envs=min(50, n),
                                     seed=self.cfg.seed)
        log.info("evaluation over %d fresh episodes (greedy): %.3f +- %.3f", n, summary["score_mean"],
                 summary["score_std"])
        self.loggers.log_scalars({"eval_score_mean": summary["score_mean"]}, step=self.counters["iteration"])
        return summary

    # ----- the run -------------------------------------------------------------------------------------
    def run(self) -> dict:
        cfg, c = self.cfg, self.counters
        log.info("training %s on case %s in %s", cfg.model.name, cfg.env.case, self.run_dir)
        self._batches = batches(self.collector, self.failure_file)
        budget = cfg.train.episodes
        bar = tqdm(total=budget, initial=min(self.tracker.episodes, budget or 0), desc="episodes", unit="ep",
                   dynamic_ncols=True, mininterval=2.0)
        t_start = time.perf_counter() - c["wall_s"]
        try:
            with StopSignals() as signals:
                self._signals = signals
                while not signals.signum:
                    t0 = time.perf_counter()
                    try:
                        batch = self._phase("collect", self.collect)
                    except WorkerFailure:
                        if signals.signum:  # the signal reached the workers too (its process group, a scheduler)
                            break
                        raise
                    t1 = time.perf_counter()
                    if signals.signum:
                        break
                    flat = self._phase("advantages", self.advantages, batch)
                    try:
                        metrics = self._phase("update", self.update, flat)
                    except TrainingDiverged as exc:
                        msg = str(exc).replace("diverged:", f"diverged at iteration {c['iteration'] + 1}:", 1)
                        raise TrainingDiverged(f"{msg}; {self.kept()}") from None
                    now = time.perf_counter()
                    metrics.update(collect_s=t1 - t0, update_s=now - t1)
                    c["wall_s"] = now - t_start
                    self._phase("log", self.log_metrics, metrics, batch, now - t0)
                    bar.update(self._new)
                    bar.set_postfix(rolling=f"{self.tracker.rolling():.2f}", it=c["iteration"], refresh=False)
                    self._phase("checkpoint", self.checkpoint)
                    if self._should_stop():
                        break
                c["wall_s"] = time.perf_counter() - t_start
                self._phase("checkpoint", self.checkpoint, True)
                if signals.signum:
                    name = signal.Signals(signals.signum).name
                    raise Interrupted(signals.signum, (
                        f"interrupted by {name}: saved {self.ckpt_dir / 'last.pt'} at iteration {c['iteration']} "
                        f"({self.tracker.episodes} episodes); continue with resume={self.ckpt_dir / 'last.pt'}"))
        finally:
            self._signals = None
            bar.close()
            self.collector.shutdown()
        self._plot()
        evaluation = self._phase("evaluate", self.evaluate) if cfg.train.eval_episodes else None
        return self.result(evaluation)

    def close(self):
        """Close the collector, the loggers and the run log (idempotent; `train` calls it however the run ended)."""
        if getattr(self, "collector", None) is not None:  # run() shuts it down; a Trainer never run has workers
            self.collector.shutdown(raise_on_error=False)
        if self.loggers is not None:
            self.loggers.close()
            self.loggers = None
        if self._log_file is not None:
            log.removeHandler(self._log_file)
            log.setLevel(self._log_level)
            self._log_file.close()
            self._log_file = None

    def _should_stop(self) -> bool:
        b, t = self.cfg.train, self.tracker
        return bool(
            (b.episodes and t.episodes >= b.episodes)
            or (b.iterations and self.counters["iteration"] >= b.iterations)
            or (b.minutes and self.counters["wall_s"] >= 60 * b.minutes)
            or (self.cfg.convergence.stop and t.converged_at is not None)
        )

    def _plot(self):
        if self.tracker.episodes:
            from atc_torchrl.evaluation.plots import learning_curve

            t = self.tracker
            learning_curve(t.stats["score"], t.aircraft, self.run_dir / "learning_curve.png", t.window,
                           t.converged_at, f"{self.cfg.model.name} on case {self.cfg.env.case}")

    def payload(self, weights: dict | None = None, env: bool = True) -> dict:
        """A checkpoint: config, weights, optimiser, counters, episodes, RNG streams, in-process episodes."""
        p = {
            "config": yaml.safe_dump(self.cfg.to_dict(), sort_keys=False),
            "loss": weights if weights is not None else self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "counters": dict(self.counters),
            "tracker": self.tracker.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "minibatches": self.gen.get_state()},
        }
        state = self.env.state_dict() if (env and self.env is not None) else None
        if state is not None:  # in-process: the simulator is tensors, so a resumed run continues the same episodes
            p["env"] = state
        return p

    def result(self, evaluation) -> dict:
        c, t = self.counters, self.tracker
        return {
            "eval": evaluation,
            "case": self.cfg.env.case,
            "model": self.cfg.model.name,
            "episodes": t.episodes,
            "iterations": c["iteration"],
            "score_rolling": round(t.rolling(), 4),
            "best_score": c["best_score"] if math.isfinite(c["best_score"]) else None,
            "converged_at_episode": t.converged_at,
            "skipped_steps": self.guard.skipped,
            "wall_s": round(c["wall_s"], 1),
            "episodes_per_s": round(t.episodes / max(c["wall_s"], 1e-9), 3),
            "agent_steps_per_s": round(c["agent_steps"] / max(c["wall_s"], 1e-9)),
            "run_dir": str(self.run_dir),
            "checkpoint": str(self.ckpt_dir / "last.pt"),
        }


def train(cfg, run_dir: str | Path, hooks=()) -> dict:
    """Train with `cfg` (a TrainConfig, a composed Hydra config or a plain dict) in `run_dir`."""
    trainer = Trainer(cfg, run_dir, hooks)
    try:
        return trainer.run()
    finally:
        trainer.close()
