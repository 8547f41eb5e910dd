"""The training run: its loop of named phases (collect, advantages, update, log, checkpoint) and its hooks.

    Trainer(cfg, run_dir, hooks=[...]).run() -> result dict        (train.py: `train(cfg, run_dir)`)

Hooks (training/hooks.py) see every phase start and end, the resume, the end of the loop and of the run. The
Trainer's own hooks, run after the given ones: best.pt's selection ("select" phase, training/selection.py),
the learning curve and the final evaluation ("evaluate" phase, training/final.py).

What the loop guarantees (it never loses good work):
- a non-finite loss, gradient or weight skips that optimiser step; `algo.max_bad_steps` in a row stop the
  run with one line (TrainingDiverged); non-finite weights are never saved;
- best.pt holds the best weights so far (the rule and its bookkeeping: training/selection.py), and a resumed
  run carries them on;
- the selection and the final evaluation draw nothing from the training's random streams (a run with them
  trains the same weights as one without);
- SIGINT / SIGTERM end the current phase, save checkpoints/last.pt and raise Interrupted (exit 130 / 143);
- resume applies this run's hyperparameters to the restored optimiser, and continues the saved episodes
  only when the env config is unchanged (otherwise it starts fresh episodes, and says so);
- the run directory and its log (train.log) exist before any work starts.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Iterable
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from atc_torchrl.airspace import resolve_case
from atc_torchrl.checkpoint import (
    checkpoint_config, load_checkpoint, load_model_weights, save_checkpoint,
)
from atc_torchrl.config import TrainConfig, require_device, to_train_config, typed
from atc_torchrl.envs.config import EnvConfig
from atc_torchrl.errors import ConfigError, Interrupted, TrainingDiverged, WorkerFailure
from atc_torchrl.models import make_actor_critic
from atc_torchrl.training.collect import batches, make_collector, sync_weights
from atc_torchrl.training.episodes import EpisodeTracker
from atc_torchrl.training.final import FinalEvaluation, LearningCurve
from atc_torchrl.training.hooks import Hook
from atc_torchrl.training.imitation import start_network
from atc_torchrl.training.kickstart import add_teacher_actions, kick_coef
from atc_torchrl.training.loggers import make_loggers
from atc_torchrl.training.ppo import FiniteGuard, add_advantages, make_loss, ppo_update, valid_entries
from atc_torchrl.training.selection import NO_BEST, BestModel
from atc_torchrl.training.signals import StopSignals
from atc_torchrl.utils.hardware import torch_threads
from atc_torchrl.utils.seeding import derive_seed

log = logging.getLogger("atc_torchrl")


class Trainer:
    def __init__(self, cfg, run_dir: str | Path, hooks: Iterable[Hook] = ()):
        self.cfg: TrainConfig = to_train_config(cfg)
        self.run_dir = Path(run_dir)
        self.hooks = [*hooks, BestModel(self.cfg.checkpoint, self.cfg.convergence.window), LearningCurve(),
                      FinalEvaluation()]  # the given hooks first: they see best.pt written by the checkpoint phase
        self.phase: str | None = None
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
        self.device = require_device(cfg.device)
        torch.manual_seed(derive_seed(cfg.seed, "torch"))  # (seeds CUDA's generators too)
        self.actor, critic = make_actor_critic(cfg.model.name, **cfg.model.net_kwargs())
        self.actor.to(self.device)  # the critic shares its body
        self.body = self.actor.module[0]
        self.loss = make_loss(self.actor, critic, cfg.algo)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.algo.lr)
        self.guard = FiniteGuard(cfg.algo.max_bad_steps)
        self.tracker = EpisodeTracker(cfg.env.aircraft, cfg.convergence.window)
        self.sector_names = [sec.name for sec in resolve_case(cfg.env.case)]  # case D: A, B, C
        self.counters = {"iteration": 0, "frames": 0, "agent_steps": 0, "wall_s": 0.0, **NO_BEST}
        self.gen = torch.Generator().manual_seed(derive_seed(cfg.seed, "minibatches"))
        self._signals: StopSignals | None = None  # while run() runs
        self.saved: dict[str, int] = {}  # checkpoint name -> the iteration it was saved at, in this run
        self.resumed = self._load_start()
        self.failure_file = self.run_dir / "worker_failure.txt"
        self.failure_file.unlink(missing_ok=True)
        os.environ[WorkerFailure.FILE_VAR] = str(self.failure_file)  # worker processes inherit it
        c = cfg.collector
        self.collector, self.env = make_collector(cfg.env, self.actor, c.workers, c.envs_per_process, c.steps, cfg.seed,
                                                  whole_episodes=c.whole_episodes, backend=c.backend,
                                                  ray_address=c.ray_address, ray_num_cpus=c.ray_num_cpus,
                                                  device=self.device, method=c.start_method)
        self._restore_episodes()
        (self.run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        self.loggers = make_loggers(cfg.logger, self.run_dir, self.run_dir.name)
        self.loggers.log_hparams(cfg.to_dict())

    # ----- start: resume or init_from ----------------------------------------------------------------------
    def _load_start(self) -> dict | None:
        cfg = self.cfg
        if cfg.init_from:
            load_model_weights(self.loss, load_checkpoint(cfg.init_from)["loss"], cfg.init_from)
            log.info("initialised the network from %s", cfg.init_from)
        if not cfg.resume:  # imitation of the oracle, the kickstart's teacher (training/imitation.py)
            start_network(self.loss, cfg, self.run_dir)
            return None
        ck = load_checkpoint(cfg.resume)
        lacking = [k for k in ("optim", "rng", "tracker", "counters") if k not in ck]
        if lacking:  # e.g. a shipped policy (policies/): weights and config only
            raise ConfigError(
                f"resume={cfg.resume}: the file holds no training state ({', '.join(lacking)} missing), only "
                "weights: start a new run from them with init_from= instead"
            )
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
        self._set_cuda_rng(ck["rng"])
        for h in self.hooks:
            h.on_resume(self, ck)
        c = self.counters
        log.info("resumed from %s at iteration %d (%d episodes, best.pt score %.3f)", cfg.resume,
                 c["iteration"], self.tracker.episodes, c["best_score"])
        ck["env_diff"] = sorted(k for k, v in vars(saved).items() if getattr(cfg.env, k) != v)
        return ck

    def _restore_episodes(self):
        ck = self.resumed
        if ck is None:
            return
        if self.env is None or "env" not in ck:
            why = ("every update plays whole episodes" if self.cfg.collector.whole_episodes
                   else "the episodes ran in worker processes" if self.env is None
                   else "the checkpoint holds no episodes in flight")
            log.info("resume starts fresh episodes (%s)", why)
        elif ck["env_diff"]:
            log.info("resume starts fresh episodes: the env config differs from the checkpoint's in %s",
                     ", ".join(f"env.{k}" for k in ck["env_diff"]))
        else:
            self.env.load_state_dict(ck["env"])
            self.collector.reset()  # the collector's first observation: the restored episodes
            log.info("the in-process simulator state is restored: the run continues the same episodes")
        torch.set_rng_state(ck["rng"]["torch"])  # after building: construction may draw random numbers
        self._set_cuda_rng(ck["rng"])

    def _set_cuda_rng(self, rng: dict):
        """The saved CUDA generator (action sampling on the GPU), when both runs use the GPU."""
        if self.device.type == "cuda" and "cuda" in rng:
            torch.cuda.set_rng_state(rng["cuda"], self.device)

    # ----- phases --------------------------------------------------------------------------------------
    def run_phase(self, name: str, fn, *args):
        """fn(*args) as the phase `name`: every hook sees it start and end (training/hooks.py)."""
        self.phase = name
        for h in self.hooks:
            h.on_phase_start(self, name)
        value = fn(*args)
        for h in self.hooks:
            h.on_phase_end(self, name, value)
        self.phase = None
        return value

    def collect(self):
        """The next batch [W*E, T], its finished episodes recorded."""
        with torch_threads(min(self.cfg.threads, self.cfg.collector.threads)):
            batch = next(self._batches, None)
        if batch is None:
            raise RuntimeError("the collector stopped yielding batches")
        batch = batch.reshape(-1, batch.shape[-1])
        self._new = self.tracker.add(batch)
        return batch

    def advantages(self, batch):
        add_advantages(batch, self.body, self.cfg.algo.gamma, self.cfg.algo.gae_lambda)
        flat = valid_entries(batch)  # with the teacher's actions while kickstarting (training/kickstart.py)
        kicking = kick_coef(self.cfg.algo, self.tracker.episodes) > 0
        return add_teacher_actions(flat, self.cfg.algo.kickstart, self.run_dir) if kicking else flat

    def update(self, flat):
        kick = kick_coef(self.cfg.algo, self.tracker.episodes)
        metrics = ppo_update(self.loss, self.optim, flat, self.cfg.algo, self.gen, self.guard, kick=kick)
        if kick > 0:
            metrics["kickstart_coef"] = kick
        if not self.stopping:  # no more batches, no weights to send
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
        if ("agents", "advisory_lock") in batch.keys(True) and agent_steps:  # steps the env overrode (not trained on)
            metrics["overridden_fraction"] = float((batch.get(("agents", "advisory_lock"))[mask] > 0).float().mean())
        if len(self.sector_names) > 1:  # a mix (case D): each sector's own rolling score shows where it errs
            metrics.update({f"score_rolling_{name}": v for name, v in
                            zip(self.sector_names, t.rolling_by_sector(len(self.sector_names)))})
        if self._new:  # only iterations in which episodes ended have these
            metrics.update(score_mean=t.recent("score", self._new), los_per_episode=t.recent("los_aircraft", self._new))
        self.loggers.log_scalars(metrics, step=c["iteration"])  # non-finite values too: divergence must show
        return metrics

    def fresh_episodes(self, stream: str, n: int, progress: bool = False) -> dict:
        """The current network on n fresh episodes of `stream`, greedy and sampled (the same episodes) ->
        {mode: summary}. One torch thread (evaluation batches are small); the training's random streams are
        left as they were."""
        from atc_torchrl.evaluation.evaluate import evaluate_modes

        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []), torch_threads(1):
            played = evaluate_modes(self.body.module, self.cfg.env, n, num_envs=min(50, n), seed=self.cfg.seed,
                                    stream=stream, progress=progress, device=self.device)
        return {mode: summary for mode, (summary, _) in played.items()}

    def checkpoint(self, final: bool = False):
        """The hooks' files (best.pt), then last.pt every checkpoint.every iterations and at the end."""
        every = self.cfg.checkpoint.every
        for h in self.hooks:
            h.on_checkpoint(self)
        if final or (every > 0 and self.counters["iteration"] % every == 0):
            save_checkpoint(self.ckpt_dir / "last.pt", self.payload())
            self.saved["last.pt"] = self.counters["iteration"]

    def kept(self) -> str:
        """What is on disk from this run, for the line that ends it."""
        if not self.saved:
            return f"no checkpoint was written yet in {self.ckpt_dir}"
        return "kept: " + ", ".join(f"{self.ckpt_dir / k} (iteration {i})" for k, i in sorted(self.saved.items()))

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
                        batch = self.run_phase("collect", self.collect)
                    except WorkerFailure:
                        if signals.signum:  # the signal reached the workers too (its process group, a scheduler)
                            break
                        raise
                    t1 = time.perf_counter()
                    if signals.signum:
                        break
                    flat = self.run_phase("advantages", self.advantages, batch)
                    try:
                        metrics = self.run_phase("update", self.update, flat)
                    except TrainingDiverged as exc:
                        msg = str(exc).replace("diverged:", f"diverged at iteration {c['iteration'] + 1}:", 1)
                        raise TrainingDiverged(f"{msg}; {self.kept()}") from None
                    now = time.perf_counter()
                    metrics.update(collect_s=t1 - t0, update_s=now - t1)
                    c["wall_s"] = now - t_start
                    self.run_phase("log", self.log_metrics, metrics, batch, now - t0)
                    bar.update(self._new)
                    bar.set_postfix(rolling=f"{self.tracker.rolling():.2f}", it=c["iteration"], refresh=False)
                    for h in self.hooks:
                        h.on_iteration(self)
                    self.run_phase("checkpoint", self.checkpoint)
                    if self._should_stop():
                        break
                if not signals.signum:
                    for h in self.hooks:
                        h.on_train_end(self)
                c["wall_s"] = time.perf_counter() - t_start
                self.run_phase("checkpoint", self.checkpoint, True)
                if signals.signum:
                    name = signal.Signals(signals.signum).name
                    raise Interrupted(signals.signum, (
                        f"interrupted by {name}: saved {self.ckpt_dir / 'last.pt'} at iteration {c['iteration']} "
                        f"({self.tracker.episodes} episodes); continue with resume={self.ckpt_dir / 'last.pt'}"))
        finally:
            self._signals = None
            bar.close()
            self.collector.shutdown()
        result = self.result()
        for h in self.hooks:
            h.on_run_end(self, result)
        return result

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

    @property
    def stopping(self) -> bool:
        """A signal came: the run ends after the current phase."""
        return bool(self._signals and self._signals.signum)

    def _should_stop(self) -> bool:
        b, t = self.cfg.train, self.tracker
        return bool(
            (b.episodes and t.episodes >= b.episodes)
            or (b.iterations and self.counters["iteration"] >= b.iterations)
            or (b.minutes and self.counters["wall_s"] >= 60 * b.minutes)
            or (self.cfg.convergence.stop and t.converged_at is not None)
        )

    def payload(self, weights: dict | None = None) -> dict:
        """last.pt: config, weights, optimiser, counters, episodes, RNG streams, the hooks' state, in-process
        episodes. With `weights` (best.pt): those weights, and neither the hooks' state nor the episodes."""
        p = {
            "config": yaml.safe_dump(self.cfg.to_dict(), sort_keys=False),
            "loss": weights if weights is not None else self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "counters": dict(self.counters),
            "tracker": self.tracker.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "minibatches": self.gen.get_state(),
                    **({"cuda": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {})},
        }
        if weights is not None:
            return p
        for h in self.hooks:
            p.update(h.state_dict())  # best.pt's contents (training/selection.py)
        state = self.env.state_dict() if self.env is not None else None
        if state is not None:  # in-process: the simulator is tensors, so a resumed run continues the same episodes
            p["env"] = state
        return p

    def result(self) -> dict:
        """The run's result; the hooks' on_run_end fill in "eval" and best.pt's entries."""
        c, t = self.counters, self.tracker
        return {
            "eval": None,  # {"greedy": summary, "sampled": summary} on the stream "eval" (training/final.py)
            "case": self.cfg.env.case,
            "model": self.cfg.model.name,
            "episodes": t.episodes,
            "iterations": c["iteration"],
            "score_rolling": round(t.rolling(), 4),
            "best_score": None,  # best.pt's score, episode and how it was chosen (training/selection.py)
            "best_episode": None,
            "best": None,
            "converged_at_episode": t.converged_at,
            "skipped_steps": self.guard.skipped,
            "wall_s": round(c["wall_s"], 1),
            "episodes_per_s": round(t.episodes / max(c["wall_s"], 1e-9), 3),
            "agent_steps_per_s": round(c["agent_steps"] / max(c["wall_s"], 1e-9)),
            "run_dir": str(self.run_dir),
            "checkpoint": str(self.ckpt_dir / "last.pt"),
        }


def train(cfg, run_dir: str | Path, hooks: Iterable[Hook] = ()) -> dict:
    """Train with `cfg` (a TrainConfig, a composed Hydra config or a plain dict) in `run_dir`."""
    trainer = Trainer(cfg, run_dir, hooks)
    try:
        return trainer.run()
    finally:
        trainer.close()
