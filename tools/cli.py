"""What every tool's command line shares (`python -m tools.NAME`): usage errors and the project's
ConfigError as one `error:` line with exit code 2, instead of argparse's usage block or a traceback."""
from __future__ import annotations

import argparse
import functools
import sys

from src.errors import ConfigError


class ArgumentParser(argparse.ArgumentParser):
    """argparse, with a usage error printed as one line (argparse prints the usage and the error)."""

    def error(self, message: str):
        self.exit(2, f"error: {self.prog}: {message} (--help lists the options)\n")


def one_line_errors(main):
    """Decorate a tool's `main(argv) -> int`: a ConfigError (bad config, checkpoint, data file or
    tracking store) becomes `error: <message>` on stderr and exit code 2."""

    @functools.wraps(main)
    def wrapper(argv=None) -> int:
        try:
            return main(argv)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2

    return wrapper
