"""The Trainer's Hook interface: what watches or extends the training loop plugs in here, without patching it.

The Trainer (training/trainer.py) runs its own hooks (best.pt's selection: training/selection.py; the
learning curve and the final evaluation: training/final.py) after the ones it is given, through the same
calls, in this order:

    on_resume(trainer, checkpoint)         resume=: once, while the Trainer is built
    each iteration:
      on_phase_start / on_phase_end        "collect", "advantages", "update", "log"
      on_iteration(trainer)                between "log" and "checkpoint": the selection runs "select" here
      on_phase_start / on_phase_end        "checkpoint" (each hook's on_checkpoint runs in it, then last.pt)
    on_train_end(trainer)                  the loop stopped on its budget or at convergence (not on a signal):
                                           the selection scores the final weights here ("select")
    on_phase_start / on_phase_end          the final "checkpoint" (after a signal too)
    on_run_end(trainer, result)            the collector is shut down: the plot, then the "evaluate" phase

A hook runs a phase of its own with `trainer.run_phase(name, fn, *args)` from on_iteration, on_train_end or
on_run_end (never inside another phase): every hook sees it start and end, `trainer.phase` names it meanwhile.
`trainer.stopping` is true once SIGINT / SIGTERM came (the run then ends after the current phase).
"""

from __future__ import annotations

PHASES = ("collect", "advantages", "update", "log", "select", "checkpoint", "evaluate")


class Hook:
    """Override what you need; every call gets the Trainer (training/trainer.py: its cfg, counters, tracker,
    loss, loggers, run_dir). Watching hooks only read it; the Trainer's own hooks also keep best.pt's counters."""

    def on_resume(self, trainer, checkpoint: dict):
        """The run resumes from `checkpoint` (the loaded last.pt). The weights, optimiser, counters, episode
        tracker and RNG streams are restored already; put back what `state_dict` saved."""

    def on_phase_start(self, trainer, phase: str):
        """`phase` (one of PHASES) starts; `trainer.phase` is its name until it ends."""

    def on_phase_end(self, trainer, phase: str, value):
        """`phase` ended with `value`: the batch [W*E, T] (collect), the flat valid entries (advantages), the
        metrics dict (update, log), the selection's record (select: its scores, and whether best.pt takes
        these weights), None (checkpoint), {mode: summary} (evaluate)."""

    def on_iteration(self, trainer):
        """An iteration's weights are updated and logged (trainer.counters["iteration"] counts it); its
        checkpoint phase comes next. Called after a signal too (see trainer.stopping)."""

    def on_checkpoint(self, trainer):
        """Inside the checkpoint phase, before last.pt is written (when due): write the hook's own files."""

    def state_dict(self) -> dict:
        """Entries last.pt carries for this hook (merged into its payload; read back in on_resume)."""
        return {}

    def on_train_end(self, trainer):
        """The loop stopped on its budget or at convergence, before the final checkpoint phase."""

    def on_run_end(self, trainer, result: dict):
        """The run is over (the collector shut down, not after a signal): add to or fill in `result`."""
