"""Run tasks (training jobs, evaluations) one at a time in this process or in spawned worker processes.

Each task is one line when it starts (the task's own log) and one when it ends: done with its summary, or
failed with the reason; a failure never stops the others. A task may wait for another (`after`): it starts
once that one is done, and fails at once if that one failed.

Workers run in process groups of their own, so that each gets exactly one signal: Ctrl-C or SIGTERM to the
command is passed on to every worker once (its training saves checkpoints/last.pt and stops), and the
command ends when they have stopped; a second one stops them at once.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import os
import signal
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger("atc_torchrl")


@dataclass
class Outcome:
    name: str
    ok: bool
    line: str  # the summary (done) or the reason (failed)


def _init_worker():
    import torch

    from atc_torchrl.utils.report import setup_logging

    os.setpgrp()  # a terminal's Ctrl-C reaches the command only, which passes it on once (_stop)
    torch.set_num_threads(1)  # two runs at once with one thread each use both cores
    setup_logging()
    logging.getLogger("torchrl").setLevel(logging.WARNING)


def _report(o: Outcome, ok: dict):
    ok[o.name] = o.ok
    log.info("%s: %s: %s", o.name, "done" if o.ok else "failed", o.line)


def _failure(name: str, exc: BaseException) -> Outcome:
    from atc_torchrl.errors import Interrupted

    if isinstance(exc, (Interrupted, KeyboardInterrupt)):
        raise exc
    first = (str(exc).strip().splitlines() or [""])[0]
    return Outcome(name, False, f"{type(exc).__name__}: {first}")


def execute(tasks: list, workers: int, call: Callable, after: Callable, ok: dict) -> dict[str, bool]:
    """Run `tasks` (each with a .name); call(task) -> (fn, args) (fn at module level, returning an Outcome);
    after(task) -> the name of the task it waits for, or None. `ok` holds the outcomes known before
    ({name: done}); returns it with these tasks' added."""
    pending, names = list(tasks), {t.name for t in tasks}

    def ready():
        out = []
        for t in list(pending):
            dep = after(t)
            if dep is None or ok.get(dep):
                out.append(t)
            elif dep in ok or dep not in names:  # failed, or not among these tasks
                pending.remove(t)
                _report(Outcome(t.name, False, f"{dep} is not done"), ok)
        return out

    if workers <= 1:
        while pending:
            batch = ready()
            if not batch:
                break
            for t in batch:
                pending.remove(t)
                fn, args = call(t)
                try:
                    outcome = fn(*args)
                except Exception as exc:  # noqa: BLE001 - one line, the others go on
                    outcome = _failure(t.name, exc)
                _report(outcome, ok)
        return ok
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker) as pool:
        running = {}
        try:
            while pending or running:
                # Submit only what a free worker starts now: a task waiting in the pool's queue would still
                # start after a Ctrl-C (the pool cannot cancel what it has queued).
                for t in ready()[:max(0, workers - len(running))]:
                    pending.remove(t)
                    fn, args = call(t)
                    running[pool.submit(fn, *args)] = t
                if not running:
                    break
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    t = running.pop(f)
                    try:
                        outcome = f.result()
                    except Exception as exc:  # noqa: BLE001 - a worker's exception or a dead worker
                        outcome = _failure(t.name, exc)
                    _report(outcome, ok)
        except BaseException as exc:
            _stop(pool, getattr(exc, "signum", signal.SIGINT))
            raise
    return ok


def _stop(pool: cf.ProcessPoolExecutor, signum: int):
    """Pass the signal on to every worker (a training run saves last.pt and stops), wait for them; another
    Ctrl-C meanwhile passes on a second signal, which stops them at once."""
    while True:
        for proc in mp.active_children():  # the pool's live workers (this process starts no others)
            try:
                os.kill(proc.pid, signum)
            except ProcessLookupError:
                pass
        try:
            pool.shutdown(wait=True, cancel_futures=True)
            return
        except KeyboardInterrupt:
            signum = signal.SIGINT
