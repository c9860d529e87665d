"""tools/docs_commands.py: every command of the README and the docs is registered with a check, every
registered command is still in the docs, the tests and modules it names exist, and the cheap
`run` checks run (the slow test runs every `run` and `tiny` check)."""
import ast
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tools import docs_commands as dc

ROOT = Path(__file__).resolve().parents[2]


def test_the_rule_joins_continuations_drops_comments_and_skips_output_blocks(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("\n".join([
        "```bash", "# a comment", ".venv/bin/python -m src.train --config a.yaml \\", "    seed=3   # trailing",
        "URI=sqlite:///x.db", "for i in $(.venv/bin/python -c 'print(1)'); do", "  python -m tools.sweep --cell $i",
        "done", "jid=$(sbatch --wrap \"x # not a comment\")", "(cd ../before && git status)", "```",
        "```text", ".venv/bin/python -m not.a.command", "```", "```", "tools/slurm_local.sh start",
        "tools/                  a tree line", "```"]))
    (tmp_path / "docs" / "page.md").write_text("```sh\npython3 -m venv .venv\n```\n")
    got = [(c.page, c.line, c.text) for c in dc.extract_all(tmp_path)]
    assert got == [("README.md", 3, ".venv/bin/python -m src.train --config a.yaml seed=3"),
                   ("README.md", 6, "for i in $(.venv/bin/python -c 'print(1)'); do"),
                   ("README.md", 7, "python -m tools.sweep --cell $i"),
                   ("README.md", 9, 'jid=$(sbatch --wrap "x # not a comment")'),
                   ("README.md", 10, "(cd ../before && git status)"),
                   ("README.md", 16, "tools/slurm_local.sh start"),
                   ("docs/page.md", 2, "python3 -m venv .venv")]


def test_every_docs_command_is_registered_and_every_registered_one_is_in_the_docs():
    extracted = {(c.page, c.text) for c in dc.extract_all()}
    registered = {(page, cmd) for page, cmd, _, _ in dc.entries()}  # entries() also parses every check
    assert sorted(extracted - registered) == [], "commands in the docs without a check in tools/docs_commands.yaml"
    assert sorted(registered - extracted) == [], "registered commands no page has any more"


def _tests_in(path: Path) -> set:
    return {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.FunctionDef)
            and n.name.startswith("test_")}


def test_every_named_test_exists_and_no_tiny_size_is_registered_as_hours():
    for page, cmd, kind, arg in dc.entries():
        if kind == "test":
            file, _, name = arg.partition("::")
            assert (ROOT / file).is_file(), f"{page}: {cmd}: no test file {file}"
            assert not name or name in _tests_in(ROOT / file), f"{page}: {cmd}: no test {name} in {file}"
        if kind == "hours":
            assert len(arg) > 40, f"{page}: {cmd}: an hours check says why it cannot be made tiny"


def test_every_module_a_command_runs_exists():
    modules = set()
    for page, cmd, kind, arg in dc.entries():
        for text in (cmd, arg if kind == "tiny" else ""):
            modules |= {(page, m) for m in re.findall(r"(?:python3?|torchrun)\b[^|&;]*?\s-m\s+([\w.]+)", text)}
    assert modules, "no python -m commands found"
    missing = sorted((page, m) for page, m in modules if importlib.util.find_spec(m) is None)
    assert missing == []


def test_the_list_commands_run():
    cheap = [(page, cmd) for page, cmd, kind, _ in dc.entries() if kind == "run" and cmd.endswith(("--list", "--help"))]
    assert len(cheap) >= 2
    for page, cmd in cheap:
        proc = subprocess.run(cmd, shell=True, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, f"{page}: {cmd}: {proc.stderr[-2000:]}"
        assert proc.stdout.strip()


def test_list_prints_every_command_with_its_check(capsys):
    assert dc.main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "UNREGISTERED" not in out and "NOT IN THE PAGE" not in out
    assert re.search(r"^\d+ commands: \d+ run, \d+ tiny, \d+ test, \d+ hours$", out, re.M)


@pytest.mark.slow  # 20-40 min on 2 cores: every `run` and `tiny` check, each in a fresh copy of the clone
def test_every_run_and_tiny_check_passes():
    proc = subprocess.run([sys.executable, "-m", "tools.docs_commands", "--run"], cwd=ROOT, capture_output=True,
                          text=True, timeout=7200)
    assert proc.returncode == 0, proc.stdout[-5000:]
