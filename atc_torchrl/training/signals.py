"""Graceful stops: SIGINT / SIGTERM end a training run after its current phase, with a final checkpoint."""

from __future__ import annotations

import contextlib
import logging
import signal

log = logging.getLogger("atc_torchrl")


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
