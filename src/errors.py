"""The project's one-line user errors, in a module with no project imports, so that every layer
(configs, envs, checkpoints, tracking, tools) can raise them without importing the others."""
from __future__ import annotations


class ConfigError(ValueError):
    """A bad config key, value, file or input; the message is one line naming it and what is allowed.
    The CLIs print it as `error: ...` and exit 2."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))  # one line, whatever the offending value holds
