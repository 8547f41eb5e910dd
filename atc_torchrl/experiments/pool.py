"""Run tasks (training jobs, evaluations) one at a time in this process or each in a spawned process of its own.

Each task is one line when it starts (the task's own log) and one when it ends: done with its summary, or
failed with the reason; a failure never stops the others. A task may wait for another (`after`): it starts
once that one is done, and fails at once if that one failed.

Workers run in process groups of their own, so that each gets exactly one signal: Ctrl-C or SIGTERM to the
command is passed on to every worker once (its training saves checkpoints/last.pt and stops), and the
command ends when they have stopped; a second one stops them at once.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import multiprocessing.connection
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
    # One spawned process per task rather than a ProcessPoolExecutor: a pool whose worker dies (the kernel's
    # OOM killer, a segfault) is broken, and it terminates every other running task with it.
    ctx = mp.get_context("spawn")
    running: dict = {}  # task name -> (process, the end of its pipe, task)
    try:
        while pending or running:
            # Start only what a free slot runs now: a task queued ahead would still start after a Ctrl-C.
            for t in ready()[:max(0, workers - len(running))]:
                pending.remove(t)
                fn, args = call(t)
                receive, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_run_task, args=(send, fn, args), name=f"task-{t.name}")
                proc.start()
                send.close()  # the child holds the other end
                running[t.name] = (proc, receive, t)
            if not running:
                break
            # The pipe (a result, or EOF) and the process's end: a child blocked sending a large result
            # is read here rather than waited for.
            woke = set(mp.connection.wait([x for proc, receive, _ in running.values()
                                           for x in (receive, proc.sentinel)]))
            for name, (proc, receive, t) in list(running.items()):
                if receive not in woke and proc.sentinel not in woke:
                    continue
                result = None
                if receive.poll():
                    try:
                        result = receive.recv()
                    except EOFError:  # it died before sending anything
                        pass
                proc.join()
                receive.close()
                del running[name]
                if isinstance(result, BaseException):
                    result = _failure(t.name, result)  # Interrupted / KeyboardInterrupt: raised on here
                _report(result or Outcome(t.name, False, _death(proc.exitcode)), ok)
    except BaseException as exc:
        _stop([proc for proc, _, _ in running.values()], getattr(exc, "signum", signal.SIGINT))
        raise
    return ok


def _run_task(send, fn, args):
    """A task's process: its Outcome, or the exception it raised, goes back through the pipe."""
    _init_worker()
    try:
        result = fn(*args)
    except BaseException as exc:  # noqa: BLE001 - the parent decides (a failure, or a stop to pass on)
        result = exc
    try:
        send.send(result)
    except Exception as exc:  # noqa: BLE001 - an exception that does not pickle: its text
        send.send(RuntimeError(f"{type(result).__name__}: {result} (and {type(exc).__name__} sending it)"))
    send.close()


def _death(exitcode: int | None) -> str:
    """Why a task's process ended without a result."""
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name if -exitcode in signal.valid_signals() else str(-exitcode)
        hint = " (the kernel's OOM killer sends it when memory runs out)" if exitcode == -signal.SIGKILL else ""
        return f"its process was killed by {name}{hint}; rerun the command to resume it"
    return f"its process ended with exit code {exitcode} and no result; rerun the command to resume it"


def _stop(procs: list, signum: int):
    """Pass the signal on to every running task (a training run saves last.pt and stops), wait for them;
    another Ctrl-C meanwhile passes on a second signal, which stops them at once."""
    while True:
        for proc in procs:
            if proc.is_alive():
                try:
                    os.kill(proc.pid, signum)
                except ProcessLookupError:
                    pass
        try:
            for proc in procs:
                proc.join()
            return
        except KeyboardInterrupt:
            signum = signal.SIGINT
