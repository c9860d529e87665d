"""What every command line of the project shares (`python -m src.train`, `python -m tools.NAME`):
`--help` shows each option's default, and a usage error is one `error:` line with exit code 2
(argparse prints the whole usage block first)."""
from __future__ import annotations

import argparse


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with "(default: X)" after every option that has a default (not None,
    False or an empty list) and does not already name it."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (action.option_strings and default not in (None, False, argparse.SUPPRESS) and default != []
                and "%(default)" not in text and "(default" not in text):
            text += " (default: %(default)s)"
        return text


class ArgumentParser(argparse.ArgumentParser):
    """argparse with `prog` the real command (required), defaults in --help, one-line usage errors."""

    def __init__(self, prog: str, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(prog=prog, **kwargs)

    def error(self, message: str):
        self.exit(2, f"error: {self.prog}: {message} (--help lists the options)\n")
