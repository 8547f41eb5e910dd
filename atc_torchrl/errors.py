"""One error type for every bad input a user can give (config, sector file, checkpoint).

Messages name the field, the value that was given and what is allowed, so the fix is obvious.
"""


class ConfigError(ValueError):
    """A user-facing input problem: the message says which field is wrong and how to fix it."""


class SimulatorError(RuntimeError):
    """A simulator failed mid-episode; the message names the episode, env seed, case and step to replay."""


class WorkerFailure(RuntimeError):
    """A collector worker process failed; the message is the worker's own error (episode, seed, cause)."""

    FILE_VAR = "ATC_FAILURE_FILE"  # where a failing worker leaves its message for the learner process


def report_failure(message: str):
    """Called by an environment that is about to raise: leave the message where the learner can read it."""
    import os

    path = os.environ.get(WorkerFailure.FILE_VAR)
    if path:
        with open(path, "a") as f:
            f.write(message.rstrip() + "\n")


class WriteError(RuntimeError):
    """An output could not be written (disk full, read-only folder); nothing partial was left behind."""


class TrainingDiverged(RuntimeError):
    """Too many non-finite losses or gradients in a row: the run stops and keeps its last good checkpoint."""


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM: the run saved a final checkpoint and stops (exit 128 + signal number)."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = signum

    def __reduce__(self):
        # Picklable (a worker process sends it back): otherwise the pool cannot read the first stopped job's
        # result, counts itself broken and SIGTERMs the other jobs a second time ("stop now", no checkpoint).
        return type(self), (self.signum, str(self))
