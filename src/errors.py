"""The project's one-line user errors, in a module with no project imports, so that every layer
(configs, envs, checkpoints, tracking, tools) can raise them without importing the others."""
from __future__ import annotations


class ConfigError(ValueError):
    """A bad config key, value, file or input; the message is one line naming it and what is allowed.
    The CLIs print it as `error: ...` and exit 2."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))  # one line, whatever the offending value holds


class StoreLost(RuntimeError):
    """The run's MLflow store failed while the run logged to it (its folder removed, the disk full,
    a server gone): the run stops at once rather than train on with its metrics lost."""

    exit_code = 6

    def __init__(self, uri: str, cause: BaseException, checkpoint=None, python: str = "python"):
        self.uri, self.cause = uri, cause
        lines = str(cause).strip().splitlines() or [type(cause).__name__]
        first = next((line for line in lines if "Error)" in line), lines[0])  # the database's own words
        hint = (f"its checkpoint {checkpoint} is kept: once the store is back, resume with: {python} -m src.train "
                f"--resume {checkpoint}" if checkpoint else "no checkpoint had been written")
        super().__init__(f"the MLflow store {uri} failed during the run ({first[:200]}); the run stopped; {hint}")
