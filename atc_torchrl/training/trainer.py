"""The training run as named phases: collect, advantages, update, log, select, checkpoint, then evaluate at the end.

    Trainer(cfg, run_dir, hooks=[...]).run() -> result dict        (train.py: `train(cfg, run_dir)`)

Hooks see every phase start and end (`Hook`): the benchmark times the phases and counts the network's work
through them, and anything else that must watch the loop plugs in the same way, without patching it.

What the loop guarantees (it never loses good work):
- a non-finite loss, gradient or weight skips that optimiser step; `algo.max_bad_steps` in a row stop the
  run with one line (TrainingDiverged); non-finite weights are never saved;
- best.pt holds the weights that scored best on fresh episodes of the selection seed stream ("select", which
  neither training nor the final evaluation plays): every checkpoint.select_every training episodes once
  convergence.window were played, and once more on the final weights, the current weights play
  checkpoint.select_episodes episodes greedy and sampled, ranked by the lower of the two mean scores against
  the best so far (which a resumed run carries on); best.pt and its counters record both scores, the
  episode and the iteration. With checkpoint.select_episodes=0, best.pt holds the weights that played the
  newest of the episodes of the best training rolling score (saved before the update that follows);
- the selection and the final evaluation draw nothing from the training's random streams (a run with them
  trains the same weights as one without);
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
from atc_torchrl.training.loggers import make_loggers
from atc_torchrl.training.ppo import FiniteGuard, add_advantages, make_loss, ppo_update, valid_entries
from atc_torchrl.utils.hardware import torch_threads
from atc_torchrl.utils.seeding import derive_seed

log = logging.getLogger("atc_torchrl")

PHASES = ("collect", "advantages", "update", "log", "select", "checkpoint", "evaluate")
SELECT, EVAL = "select", "eval"  # the seed streams of best.pt's selection and of the final evaluation
NO_BEST = {"best_score": -math.inf, "best_greedy": -math.inf, "best_sampled": -math.inf, "best_episode": 0,
           "best_iteration": 0, "best_rule": ""}  # the counters of best.pt before there is one (-inf: none)


class Hook:
    """Override what you need. `value` is the phase's result: the batch [W*E, T] (collect), the flat valid
    entries (advantages), the metrics dict (update, log), the selection's record (select: its scores, and
    whether best.pt takes these weights), None (checkpoint), {mode: summary} (evaluate)."""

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
        self.rule = "selection" if cfg.checkpoint.select_episodes else "training_window"  # how best.pt is chosen
        self.gen = torch.Generator().manual_seed(derive_seed(cfg.seed, "minibatches"))
        self._best = None  # the weights to write as best.pt in the checkpoint phase
        self._best_selection = None  # ... and the selection that chose them
        self._best_pt = None  # what best.pt holds (weights, counters, selection), carried in last.pt (_carry_best)
        self._selected_at = None  # the iteration of this run's last selection (the weights it scored)
        self._signals: StopSignals | None = None  # while run() runs
        self.saved: dict[str, int] = {}  # checkpoint name -> the iteration it was saved at, in this run
        self.resumed = self._load_start()
        every = cfg.checkpoint.select_every  # the next selection: at the next multiple of select_every episodes
        self._next_select = (self.tracker.episodes // every + 1) * every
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
            init = load_checkpoint(cfg.init_from)
            load_model_weights(self.loss, init["loss"], cfg.init_from)
            log.info("initialised the network from %s", cfg.init_from)
        if not cfg.resume:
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
        c = self.counters
        rule = c["best_rule"] or ("training_window" if math.isfinite(c["best_score"]) else "")  # older checkpoints
        if rule and rule != self.rule:  # the scores are not comparable: the first candidate of this run wins
            log.info("the resumed run ranked best.pt by %s (score %.3f), this one by %s: its first candidate "
                     "replaces best.pt", rule.replace("_", " "), c["best_score"], self.rule.replace("_", " "))
            c.update(NO_BEST)
        self._carry_best(ck)
        log.info("resumed from %s at iteration %d (%d episodes, best.pt score %.3f)", cfg.resume,
                 c["iteration"], self.tracker.episodes, c["best_score"])
        ck["env_diff"] = sorted(k for k, v in vars(saved).items() if getattr(cfg.env, k) != v)
        return ck

    def _carry_best(self, ck: dict):
        """last.pt carries best.pt's contents, so that a run resumed from last.pt alone (another machine, a
        fresh clone with only last.pt committed) still has the best.pt its counters describe: written again
        here when this run's folder lacks it or holds another. Older last.pt files carry none: then this
        folder's best.pt, if it is the one the counters describe, is carried on from here."""
        c, path = self.counters, self.ckpt_dir / "best.pt"
        if not math.isfinite(c["best_score"]):  # none yet, or the resumed run ranked by another rule
            return
        matches = lambda b: b.get("counters", {}).get("best_iteration") == c["best_iteration"]  # noqa: E731
        try:
            on_disk = load_checkpoint(path) if path.is_file() else None
        except ConfigError:  # unreadable: replaced by the carried one if there is one, otherwise left as it is
            on_disk = None
        carried = ck.get("best_pt")
        if carried is None:
            if on_disk is not None and matches(on_disk):
                self._best_pt = {k: on_disk.get(k) for k in ("loss", "counters", "selection")}
            return
        self._best_pt = carried
        if on_disk is None or not matches(on_disk):
            save_checkpoint(path, self._best_payload())
            self.saved["best.pt"] = c["best_iteration"]
            log.info("wrote %s from the resumed last.pt (its best weights: episode %d, score %.3f)", path,
                     c["best_episode"], c["best_score"])

    def _best_payload(self) -> dict:
        b = self._best_pt
        payload = {**self.payload(weights=b["loss"], env=False), "counters": b["counters"]}
        if b.get("selection") is not None:
            payload["selection"] = b["selection"]
        return payload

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
        """The next batch [W*E, T]; finished episodes recorded; with checkpoint.select_episodes=0, the best.pt
        candidate (the pre-update weights, which played the newest episodes of the rolling score)."""
        with torch_threads(min(self.cfg.threads, self.cfg.collector.threads)):
            batch = next(self._batches, None)
        if batch is None:
            raise RuntimeError("the collector stopped yielding batches")
        batch = batch.reshape(-1, batch.shape[-1])
        self._new = self.tracker.add(batch)
        rolling, c = self.tracker.rolling(), self.counters
        if (self.rule == "training_window" and self.tracker.episodes >= self.cfg.convergence.window
                and rolling > c["best_score"]):
            c.update(best_score=rolling, best_episode=self.tracker.episodes, best_iteration=c["iteration"] + 1,
                     best_rule=self.rule)
            self._best = {k: v.clone() for k, v in self.loss.state_dict().items()}  # these weights played them
            self._best_selection = None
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
        if len(self.sector_names) > 1:  # a mix (case D): each sector's own rolling score shows where it errs
            metrics.update({f"score_rolling_{name}": v for name, v in
                            zip(self.sector_names, t.rolling_by_sector(len(self.sector_names)))})
        if self._new:  # only iterations in which episodes ended have these
            metrics.update(score_mean=t.recent("score", self._new), los_per_episode=t.recent("los_aircraft", self._new))
        self.loggers.log_scalars(metrics, step=c["iteration"])  # non-finite values too: divergence must show
        return metrics

    def select_due(self) -> bool:
        """Whether this iteration's weights are to be scored: select_every more episodes were played (the
        first selection once convergence.window were)."""
        ck, episodes = self.cfg.checkpoint, self.tracker.episodes
        if not ck.select_episodes or episodes < self._next_select:
            return False
        self._next_select = (episodes // ck.select_every + 1) * ck.select_every
        return episodes >= self.cfg.convergence.window

    def select(self) -> dict:
        """Score the current weights on fresh episodes of the selection stream, greedy and sampled; the lower of
        the two mean scores ranks them against best.pt's, and a better one is the checkpoint phase's best.pt."""
        c, n, t0 = self.counters, self.cfg.checkpoint.select_episodes, time.perf_counter()
        summaries = self.fresh_episodes(SELECT, n)
        g, s = summaries["greedy"]["score_mean"], summaries["sampled"]["score_mean"]
        record = {"rule": "selection", "stream": SELECT, "env_seed": summaries["greedy"]["eval_seed"],
                  "episodes": n, "at_episode": self.tracker.episodes, "iteration": c["iteration"],
                  "score": min(g, s), "greedy": g, "sampled": s, "greedy_std": summaries["greedy"]["score_std"],
                  "sampled_std": summaries["sampled"]["score_std"], "wall_s": round(time.perf_counter() - t0, 2)}
        record["best"] = record["score"] > c["best_score"]
        self._selected_at = c["iteration"]
        self.loggers.log_scalars({"select_score_greedy": g, "select_score_sampled": s}, step=c["iteration"])
        what = f"selection at episode {self.tracker.episodes}: greedy {g:.3f}, sampled {s:.3f}"
        if record["best"]:
            c.update(best_score=record["score"], best_greedy=g, best_sampled=s, best_episode=self.tracker.episodes,
                     best_iteration=c["iteration"], best_rule="selection")
            self._best = {k: v.clone() for k, v in self.loss.state_dict().items()}  # the weights just scored
            self._best_selection = record
            log.info("%s -> best.pt (%d episodes each, %.1f s)", what, n, record["wall_s"])
        else:
            log.info("%s; kept best.pt (%.3f, episode %d) (%d episodes each, %.1f s)", what, c["best_score"],
                     c["best_episode"], n, record["wall_s"])
        return record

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
        every = self.cfg.checkpoint.every
        if self._best is not None:
            self._best_pt = {"loss": self._best, "counters": dict(self.counters), "selection": self._best_selection}
            save_checkpoint(self.ckpt_dir / "best.pt", self._best_payload())
            self.saved["best.pt"] = self.counters["iteration"]
            self._best = self._best_selection = None
        if final or (every > 0 and self.counters["iteration"] % every == 0):
            save_checkpoint(self.ckpt_dir / "last.pt", self.payload())
            self.saved["last.pt"] = self.counters["iteration"]

    def kept(self) -> str:
        """What is on disk from this run, for the line that ends it."""
        if not self.saved:
            return f"no checkpoint was written yet in {self.ckpt_dir}"
        return "kept: " + ", ".join(f"{self.ckpt_dir / k} (iteration {i})" for k, i in sorted(self.saved.items()))

    def evaluate(self) -> dict:
        """The final weights, greedy and sampled, on the same fresh episodes of the evaluation seed stream
        (which neither training nor the selection plays) -> {"greedy": summary, "sampled": summary}."""
        n = self.cfg.train.eval_episodes
        summaries = self.fresh_episodes(EVAL, n, progress=True)
        g, s = summaries["greedy"], summaries["sampled"]
        log.info("evaluation over %d fresh episodes: greedy %.3f +- %.3f, sampled %.3f +- %.3f", n,
                 g["score_mean"], g["score_std"], s["score_mean"], s["score_std"])
        self.loggers.log_scalars({"eval_score_mean_greedy": g["score_mean"],
                                  "eval_score_mean_sampled": s["score_mean"]}, step=self.counters["iteration"])
        return summaries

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
                    if not signals.signum and self.select_due():
                        self._phase("select", self.select)
                    self._phase("checkpoint", self.checkpoint)
                    if self._should_stop():
                        break
                if not signals.signum and cfg.checkpoint.select_episodes and self._selected_at != c["iteration"]:
                    self._phase("select", self.select)  # the final weights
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
            "rng": {"torch": torch.get_rng_state(), "minibatches": self.gen.get_state(),
                    **({"cuda": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {})},
        }
        if weights is None and self._best_pt is not None:  # last.pt: best.pt's contents too (_carry_best)
            p["best_pt"] = self._best_pt
        state = self.env.state_dict() if (env and self.env is not None) else None
        if state is not None:  # in-process: the simulator is tensors, so a resumed run continues the same episodes
            p["env"] = state
        return p

    def best(self) -> dict | None:
        """What best.pt was chosen by: the rule, its score (the lower of greedy and sampled for a selection),
        both modes' mean scores (selection), the episode count and iteration of its weights."""
        c = self.counters
        if not math.isfinite(c["best_score"]):
            return None
        finite = lambda v: v if math.isfinite(v) else None  # noqa: E731
        path = self.ckpt_dir / "best.pt"  # a resumed run writes one when it beats the score it carried on
        return {"rule": c["best_rule"], "score": c["best_score"], "greedy": finite(c["best_greedy"]),
                "sampled": finite(c["best_sampled"]), "episode": c["best_episode"], "iteration": c["best_iteration"],
                "path": str(path) if path.is_file() else None}

    def result(self, evaluation) -> dict:
        c, t = self.counters, self.tracker
        return {
            "eval": evaluation,  # {"greedy": summary, "sampled": summary} on the stream "eval", or None
            "case": self.cfg.env.case,
            "model": self.cfg.model.name,
            "episodes": t.episodes,
            "iterations": c["iteration"],
            "score_rolling": round(t.rolling(), 4),
            "best_score": c["best_score"] if math.isfinite(c["best_score"]) else None,  # best.pt's, as in "best"
            "best_episode": c["best_episode"] if math.isfinite(c["best_score"]) else None,
            "best": self.best(),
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
