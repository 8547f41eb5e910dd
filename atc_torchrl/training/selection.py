"""best.pt: the choice of the best weights of a run, as a Trainer hook (BestModel).

- checkpoint.select_episodes > 0 (rule "selection"): every checkpoint.select_every training episodes once
  convergence.window were played, and once more on the final weights, the current weights play
  checkpoint.select_episodes fresh episodes of the seed stream "select" (which neither training nor the final
  evaluation plays), greedy and sampled; the lower of the two mean scores ranks them against the best so far.
  best.pt and its counters record both scores, the episode and the iteration;
- checkpoint.select_episodes = 0 (rule "training_window"): best.pt holds the weights that played the newest
  of the episodes of the best training rolling score (saved before the update that follows).

The best_* counters live in the Trainer's counters (every checkpoint has them). last.pt carries best.pt's
contents, so a run resumed from last.pt alone gets the best.pt its counters describe; a resumed run carries
the best score on (best.pt is only replaced by a better one) unless it ranks by the other rule.
"""

from __future__ import annotations

import logging
import math
import time

from atc_torchrl.checkpoint import load_checkpoint, save_checkpoint
from atc_torchrl.errors import ConfigError
from atc_torchrl.training.hooks import Hook

log = logging.getLogger("atc_torchrl")

SELECT = "select"  # the seed stream of the selection
NO_BEST = {"best_score": -math.inf, "best_greedy": -math.inf, "best_sampled": -math.inf, "best_episode": 0,
           "best_iteration": 0, "best_rule": ""}  # the counters of best.pt before there is one (-inf: none)


class BestModel(Hook):
    def __init__(self, checkpoint_cfg, window: int):
        self.every, self.episodes, self.window = checkpoint_cfg.select_every, checkpoint_cfg.select_episodes, window
        self.rule = "selection" if self.episodes else "training_window"
        self._next_select = self.every  # the next selection: at the next multiple of select_every episodes
        self._selected_at = None  # the iteration of this run's last selection (the weights it scored)
        self._pending = None  # (weights, selection record or None) to write as best.pt in the checkpoint phase
        self._best_pt = None  # what best.pt holds (weights, counters, selection), carried in last.pt

    # ----- resume -----------------------------------------------------------------------------------------
    def on_resume(self, trainer, checkpoint):
        c = trainer.counters
        rule = c["best_rule"] or ("training_window" if math.isfinite(c["best_score"]) else "")  # older checkpoints
        if rule and rule != self.rule:  # the scores are not comparable: the first candidate of this run wins
            log.info("the resumed run ranked best.pt by %s (score %.3f), this one by %s: its first candidate "
                     "replaces best.pt", rule.replace("_", " "), c["best_score"], self.rule.replace("_", " "))
            c.update(NO_BEST)
        self._next_select = (trainer.tracker.episodes // self.every + 1) * self.every
        self._carry(trainer, checkpoint.get("best_pt"))

    def _carry(self, trainer, carried: dict | None):
        """Write best.pt from the resumed last.pt when this run's folder lacks it or holds another. Older
        last.pt files carry none: then this folder's best.pt, if it is the one the counters describe, is
        carried on from here."""
        c, path = trainer.counters, trainer.ckpt_dir / "best.pt"
        if not math.isfinite(c["best_score"]):  # none yet, or the resumed run ranked by another rule
            return
        matches = lambda b: b.get("counters", {}).get("best_iteration") == c["best_iteration"]  # noqa: E731
        try:
            on_disk = load_checkpoint(path) if path.is_file() else None
        except ConfigError:  # unreadable: replaced by the carried one if there is one, otherwise left as it is
            on_disk = None
        if carried is None:
            if on_disk is not None and matches(on_disk):
                self._best_pt = {k: on_disk.get(k) for k in ("loss", "counters", "selection")}
            return
        self._best_pt = carried
        if on_disk is None or not matches(on_disk):
            self._save(trainer)
            trainer.saved["best.pt"] = c["best_iteration"]
            log.info("wrote %s from the resumed last.pt (its best weights: episode %d, score %.3f)", path,
                     c["best_episode"], c["best_score"])

    def state_dict(self) -> dict:
        return {"best_pt": self._best_pt} if self._best_pt is not None else {}

    # ----- candidates ---------------------------------------------------------------------------------------
    def on_phase_end(self, trainer, phase, value):
        if phase == "collect" and self.rule == "training_window":
            self._training_window(trainer)

    def on_iteration(self, trainer):
        if not trainer.stopping and self._select_due(trainer):
            trainer.run_phase("select", self.select, trainer)

    def _training_window(self, trainer):
        """The pre-update weights, which played the newest episodes of the rolling score, when it is the best."""
        t, c = trainer.tracker, trainer.counters
        rolling = t.rolling()
        if t.episodes >= self.window and rolling > c["best_score"]:
            c.update(best_score=rolling, best_episode=t.episodes, best_iteration=c["iteration"] + 1,
                     best_rule=self.rule)
            self._pending = (_clone(trainer.loss.state_dict()), None)

    def _select_due(self, trainer) -> bool:
        """Whether this iteration's weights are to be scored: select_every more episodes were played (the
        first selection once convergence.window were)."""
        episodes = trainer.tracker.episodes
        if not self.episodes or episodes < self._next_select:
            return False
        self._next_select = (episodes // self.every + 1) * self.every
        return episodes >= self.window

    def on_train_end(self, trainer):
        if self.episodes and self._selected_at != trainer.counters["iteration"]:
            trainer.run_phase("select", self.select, trainer)  # the final weights

    def select(self, trainer) -> dict:
        """Score the current weights on fresh episodes of the selection stream, greedy and sampled; the lower of
        the two mean scores ranks them against best.pt's, and a better one is the checkpoint phase's best.pt."""
        c, n, at, t0 = trainer.counters, self.episodes, trainer.tracker.episodes, time.perf_counter()
        summaries = trainer.fresh_episodes(SELECT, n)
        g, s = summaries["greedy"]["score_mean"], summaries["sampled"]["score_mean"]
        record = {"rule": "selection", "stream": SELECT, "env_seed": summaries["greedy"]["eval_seed"],
                  "episodes": n, "at_episode": at, "iteration": c["iteration"],
                  "score": min(g, s), "greedy": g, "sampled": s, "greedy_std": summaries["greedy"]["score_std"],
                  "sampled_std": summaries["sampled"]["score_std"], "wall_s": round(time.perf_counter() - t0, 2)}
        record["best"] = record["score"] > c["best_score"]
        self._selected_at = c["iteration"]
        trainer.loggers.log_scalars({"select_score_greedy": g, "select_score_sampled": s}, step=c["iteration"])
        what = f"selection at episode {at}: greedy {g:.3f}, sampled {s:.3f}"
        if record["best"]:
            c.update(best_score=record["score"], best_greedy=g, best_sampled=s, best_episode=at,
                     best_iteration=c["iteration"], best_rule="selection")
            self._pending = (_clone(trainer.loss.state_dict()), record)  # the weights just scored
            log.info("%s -> best.pt (%d episodes each, %.1f s)", what, n, record["wall_s"])
        else:
            log.info("%s; kept best.pt (%.3f, episode %d) (%d episodes each, %.1f s)", what, c["best_score"],
                     c["best_episode"], n, record["wall_s"])
        return record

    # ----- best.pt --------------------------------------------------------------------------------------------
    def on_checkpoint(self, trainer):
        if self._pending is not None:
            weights, selection = self._pending
            self._best_pt = {"loss": weights, "counters": dict(trainer.counters), "selection": selection}
            self._save(trainer)
            trainer.saved["best.pt"] = trainer.counters["iteration"]
            self._pending = None

    def _save(self, trainer):
        b = self._best_pt
        payload = {**trainer.payload(weights=b["loss"]), "counters": b["counters"]}
        if b.get("selection") is not None:
            payload["selection"] = b["selection"]
        save_checkpoint(trainer.ckpt_dir / "best.pt", payload)

    def on_run_end(self, trainer, result):
        """result's best_score, best_episode and best: what best.pt was chosen by (the rule, its score, both
        modes' mean scores for a selection, the episode count and iteration of its weights), or None."""
        c = trainer.counters
        if not math.isfinite(c["best_score"]):
            return
        finite = lambda v: v if math.isfinite(v) else None  # noqa: E731
        path = trainer.ckpt_dir / "best.pt"  # a resumed run writes one when it beats the score it carried on
        result.update(best_score=c["best_score"], best_episode=c["best_episode"], best={
            "rule": c["best_rule"], "score": c["best_score"], "greedy": finite(c["best_greedy"]),
            "sampled": finite(c["best_sampled"]), "episode": c["best_episode"], "iteration": c["best_iteration"],
            "path": str(path) if path.is_file() else None})


def _clone(state: dict) -> dict:
    return {k: v.clone() for k, v in state.items()}
