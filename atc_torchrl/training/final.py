"""What a finished run adds to its folder and result, as Trainer hooks: the learning curve (learning_curve.png)
and the final evaluation (result["eval"]). Neither runs after a signal or a failure."""

from __future__ import annotations

import logging

from atc_torchrl.training.hooks import Hook

log = logging.getLogger("atc_torchrl")

EVAL = "eval"  # the seed stream of the final evaluation


class LearningCurve(Hook):
    """learning_curve.png in the run folder: the training scores, their rolling mean and the convergence."""

    def on_run_end(self, trainer, result):
        t = trainer.tracker
        if t.episodes:
            from atc_torchrl.evaluation.plots import learning_curve

            learning_curve(t.stats["score"], t.aircraft, trainer.run_dir / "learning_curve.png", t.window,
                           t.converged_at, f"{trainer.cfg.model.name} on case {trainer.cfg.env.case}")


class FinalEvaluation(Hook):
    """The "evaluate" phase: the final weights, greedy and sampled, on the same train.eval_episodes fresh
    episodes of the evaluation seed stream (which neither training nor the selection plays) ->
    result["eval"] = {"greedy": summary, "sampled": summary}."""

    def on_run_end(self, trainer, result):
        if trainer.cfg.train.eval_episodes:
            result["eval"] = trainer.run_phase("evaluate", self.evaluate, trainer)

    def evaluate(self, trainer) -> dict:
        n = trainer.cfg.train.eval_episodes
        summaries = trainer.fresh_episodes(EVAL, n, progress=True)
        g, s = summaries["greedy"], summaries["sampled"]
        log.info("evaluation over %d fresh episodes: greedy %.3f +- %.3f, sampled %.3f +- %.3f", n,
                 g["score_mean"], g["score_std"], s["score_mean"], s["score_std"])
        trainer.loggers.log_scalars({"eval_score_mean_greedy": g["score_mean"],
                                     "eval_score_mean_sampled": s["score_mean"]}, step=trainer.counters["iteration"])
        return summaries
