"""Every command in the README and the docs, and how each is checked.

    python -m tools.docs_commands --list [--only PATTERN]     each command, its page and its check
    python -m tools.docs_commands --run [--only PATTERN] [--keep DIR]
                                  run the `run` and `tiny` checks, each in a fresh copy of the clone

What counts as a command. The pages are README.md and docs/**/*.md. In their fenced code blocks
whose info string is `bash`, `sh`, `shell` or empty (other blocks, e.g. ```text, are output), a line
ending in `\\` is joined with the next, full-line comments (`#...`, `#!`, `#SBATCH`) and trailing
` # comments` outside quotes are dropped. A logical line is a command when its first word, after a
leading `(`, `NAME=$(` or `for NAME in $(` is stripped, is `.venv/bin/<anything>`, `python`,
`python3`, `pip`, `bash`, `sh`, `git`, `cd`, `torchrun`, `srun`, `sbatch`, `mlflow` or a script path
`tools/<name>.sh|.py`. Shell plumbing around commands (`NAME=value` assignments, `do`/`done`) is not
a command.

The registry, tools/docs_commands.yaml, maps each page to its commands (the exact text as
extracted) and each command to one check:

    run               it runs as it stands in a few seconds (--help, --list, --dry-run, a render of
                      a committed JSON)
    tiny: COMMAND     the same command at a tiny size (overrides appended or substituted, a
                      placeholder filled with what an earlier tiny command of the same check made)
    test: FILE::NAME  a named test runs the same code path (the default suite or -m slow)
    hours: REASON     it cannot be made tiny (a 50M-step job, a sweep of hundreds of runs, a cluster
                      that is not here); the reason says how to check it otherwise (its --dry-run)

--run runs each `run` and `tiny` check with bash in a fresh copy of the clone's files (git's tracked
and untracked, not ignored, files; .venv linked), with MLFLOW_TRACKING_URI pointed into that copy,
so nothing lands in the repository's mlruns/, outputs/ or docs/ (it checks that docs/'s result files
and the files in mlruns/ and outputs/ are unchanged afterwards). It prints pass/fail per command with its wall time and exits 1 if any
failed (tests/tools/test_docs_commands.py: every command registered, every registered command in
the docs, every test named exists, every module named exists, the --help ones run).
"""
from __future__ import annotations

import fnmatch
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from src.cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[1]
REGISTRY = ROOT / "tools" / "docs_commands.yaml"
SHELL_BLOCKS = {"bash", "sh", "shell", ""}
STARTERS = {"python", "python3", "python3.11", "python3.12", "pip", "bash", "sh", "git", "cd", "torchrun", "srun", "sbatch", "mlflow"}
KINDS = ("run", "tiny", "test", "hours")
TIMEOUT_S = 1800


@dataclass(frozen=True)
class Command:
    page: str   # relative to the root, e.g. docs/multiscene.md
    line: int   # the first line of the command on its page
    text: str   # the logical line: continuations joined, comments dropped


def pages(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def _strip_comment(line: str) -> str:
    """`line` without a trailing ` # comment` outside quotes (a `#` inside a word, e.g. `#/`, stays)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip()
    return line.rstrip()


def first_word(text: str) -> str:
    s = text.lstrip()
    s = re.sub(r"^\(\s*", "", s)
    s = re.sub(r"^[A-Za-z_][A-Za-z0-9_]*=\$\(\s*", "", s)
    s = re.sub(r"^for\s+[A-Za-z_][A-Za-z0-9_]*\s+in\s+\$\(\s*", "", s)
    return s.split()[0] if s.split() else ""


def is_command(text: str) -> bool:
    w = first_word(text)
    return (w in STARTERS or w.startswith(".venv/bin/") or bool(re.fullmatch(r"tools/[\w./-]+\.(sh|py)", w)))


def extract(path: Path, root: Path = ROOT) -> list[Command]:
    """The commands of one page (module docstring's rule), in page order."""
    rel = path.relative_to(root).as_posix()
    out, block, pending, start = [], None, "", 0
    for n, raw in enumerate(path.read_text().split("\n"), 1):
        fence = re.match(r"^\s*(```+|~~~+)\s*([\w+-]*)", raw)
        if fence:
            block = fence.group(2).lower() if block is None else None
            pending = ""
            continue
        if block is None or block not in SHELL_BLOCKS:
            continue
        if not pending:
            start = n
            if raw.lstrip().startswith("#"):
                continue
        line = raw.rstrip()
        if line.endswith("\\"):
            pending += _strip_comment(line[:-1]).strip() + " "
            continue
        text = (pending + _strip_comment(line).strip()).strip()
        pending = ""
        if text and is_command(text):
            out.append(Command(rel, start, text))
    return out


def extract_all(root: Path = ROOT) -> list[Command]:
    return [c for p in pages(root) for c in extract(p, root)]


def load_registry(path: Path = REGISTRY) -> dict[str, dict[str, str]]:
    """{page: {command: check}} from the YAML (each page a list of {cmd, check})."""
    data = yaml.safe_load(path.read_text()) or {}
    return {page: {e["cmd"]: e["check"] for e in entries} for page, entries in data.items()}


def kind(check: str) -> tuple[str, str]:
    """('run', '') | ('tiny', COMMAND) | ('test', FILE::NAME) | ('hours', REASON)."""
    if check.strip() == "run":
        return "run", ""
    name, _, rest = check.partition(":")
    if name not in KINDS[1:] or not rest.strip():
        raise ValueError(f"not a check: {check!r} (run | tiny: CMD | test: FILE::NAME | hours: REASON)")
    return name, rest.strip()


def entries(registry=None) -> list[tuple[str, str, str, str]]:
    """(page, command, kind, argument) for every registered command."""
    registry = load_registry() if registry is None else registry
    return [(page, cmd, *kind(check)) for page, cmds in registry.items() for cmd, check in cmds.items()]


def clone_copy(dest: Path, root: Path = ROOT) -> Path:
    """The clone's files (tracked and untracked, not ignored) copied to `dest`, .venv linked."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = root / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)
    if (root / ".venv").exists():
        (dest / ".venv").symlink_to(root / ".venv")
    return dest


def _watched(root: Path) -> tuple:
    """What a check must not touch: docs/ (git's view of it) and the files under mlruns/ and outputs/."""
    docs = subprocess.run(["git", "status", "--porcelain", "--", ":(glob)docs/*/**"], cwd=root,
                          capture_output=True, text=True).stdout  # the result files (the pages are edited by hand)
    stamps = tuple(sorted((str(p), p.stat().st_mtime_ns) for d in ("mlruns", "outputs") if (root / d).is_dir()
                          for p in (root / d).glob("*") if p.is_file()))
    return docs, stamps


def run_one(command: str, keep: Path | None, label: str) -> tuple[int, float, str]:
    """`command` in a fresh copy of the clone: (exit code, wall seconds, the output's tail)."""
    tmp = Path(tempfile.mkdtemp(prefix="docs_cmd_", dir=keep))
    try:
        work = clone_copy(tmp / "clone")
        env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{work}/mlruns/mlflow.db", "PYTHONPATH": str(work),
               "TMPDIR": str(tmp)}
        t0 = time.monotonic()
        try:
            proc = subprocess.run(["bash", "-c", "set -eo pipefail\n" + command], cwd=work, env=env, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=TIMEOUT_S)
            code, output = proc.returncode, proc.stdout
        except subprocess.TimeoutExpired as e:
            code, output = 124, (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        return code, time.monotonic() - t0, output[-3000:]
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m tools.docs_commands", description=__doc__.split("\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--list", action="store_true", help="print each command with its page and check")
    mode.add_argument("--run", action="store_true", help="run the `run` and `tiny` checks in fresh copies")
    p.add_argument("--only", default=None, metavar="PATTERN",
                   help="only commands whose page or text contains PATTERN (or matches it as a glob)")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep each check's copy under DIR")
    args = p.parse_args(argv)
    registered = entries()
    extracted = {(c.page, c.text) for c in extract_all()}
    if args.only:
        registered = [e for e in registered if args.only in e[0] or args.only in e[1]
                      or fnmatch.fnmatch(e[1], args.only)]
    if args.list:
        for page, cmd, k, arg in registered:
            missing = "" if (page, cmd) in extracted else "  [NOT IN THE PAGE]"
            print(f"{page}: {cmd}\n    {k}{': ' + arg if arg else ''}{missing}")
        unregistered = extracted - {(e[0], e[1]) for e in entries()}
        for page, cmd in sorted(unregistered):
            print(f"{page}: {cmd}\n    UNREGISTERED")
        counts = {k: sum(e[2] == k for e in registered) for k in KINDS}
        print(f"{len(registered)} commands: " + ", ".join(f"{n} {k}" for k, n in counts.items()))
        return 1 if unregistered else 0
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    before = _watched(ROOT)
    failed, t_all = [], time.monotonic()
    todo = [e for e in registered if e[2] in ("run", "tiny")]
    done: dict = {}  # one run per distinct check (a script that checks several commands of a page runs once)
    for i, (page, cmd, k, arg) in enumerate(todo, 1):
        command = cmd if k == "run" else arg
        if command not in done:
            done[command] = run_one(command, args.keep, f"{page}:{i}")
        code, wall, tail = done[command]
        ok = code == 0
        print(f"{'PASS' if ok else 'FAIL'} {wall:7.1f} s  [{k}] {page}: {cmd}", flush=True)
        if not ok:
            failed.append((page, cmd))
            print("    exit " + str(code) + "; the output's tail:\n" + "\n".join("    | " + l for l in tail.splitlines()[-25:]),
                  flush=True)
    after = _watched(ROOT)
    if after != before:
        print("FAIL the repository's docs/, mlruns/ or outputs/ changed during the checks", flush=True)
        failed.append(("", "the repository changed"))
    print(f"{len(todo) - len(failed)} of {len(todo)} passed in {time.monotonic() - t_all:.0f} s"
          + "".join(f"\n  failed: {page}: {cmd}" for page, cmd in failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
