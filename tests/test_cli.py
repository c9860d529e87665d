"""Every command line (`python -m src.train`, `src.evaluate`, `tools.*`): `--help` names the real
command, every option has a help text and shows its default, and a usage error is one line."""
import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from src.cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ["src.train", "src.evaluate"] + sorted(
    ".".join(p.relative_to(ROOT).with_suffix("").parts) for p in (ROOT / "tools").rglob("*.py")
    if p.stem not in ("__init__", "cli") and p.parent.name != "quality"  # mutmut's CLI; planted bugs' argv
    and "ArgumentParser(" in p.read_text())


class Parsed(Exception):
    pass


@pytest.mark.parametrize("command", COMMANDS)
def test_help_names_the_command_and_every_option_has_help_and_its_default(command, monkeypatch):
    seen = []

    def capture(self, *args, **kwargs):
        seen.append(self)
        raise Parsed

    monkeypatch.setattr(ArgumentParser, "parse_args", capture)
    monkeypatch.setattr(ArgumentParser, "parse_intermixed_args", capture)
    module = importlib.import_module(command)
    entry = getattr(module, "parse_args", None) or module.main
    with pytest.raises(Parsed):
        entry([])
    (parser,) = seen
    assert parser.prog == f"python -m {command}"
    text = parser.format_help()
    assert text.startswith(f"usage: python -m {command}")
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help, f"{command}: {name} has no help"
        if action.option_strings and action.default not in (None, False, [], argparse.SUPPRESS):
            assert "(default" in parser._get_formatter()._expand_help(action) or \
                "(default" in (action.help or ""), f"{command}: {name} does not show its default"


def test_a_usage_error_is_one_line_with_exit_2():
    proc = subprocess.run([sys.executable, "-m", "tools.sweep", "--bogus"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    (line,) = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and line.startswith("error: python -m tools.sweep: ") and \
        line.endswith("(--help lists the options)") and "--bogus" in line or "required" in line, proc.stderr
