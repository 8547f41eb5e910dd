"""One error type for every bad input a user can give (config, sector file, checkpoint).

Messages name the field, the value that was given and what is allowed, so the fix is obvious.
"""


class ConfigError(ValueError):
    """A user-facing input problem: the message says which field is wrong and how to fix it."""
