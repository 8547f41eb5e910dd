"""One error type for every bad input a user can give (config, sector file, checkpoint).

Messages name the field, the value that was given and what is allowed, so the fix is obvious.
"""


class ConfigError(ValueError):
    """A user-facing input problem: the message says which field is wrong and how to fix it."""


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
