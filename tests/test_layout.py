"""docs/layout.md names every module under src/ and tools/, each in its folder's entry."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KINDS = (".py", ".sh", ".yaml")


def layout_entries(text: str) -> dict:
    """The code blocks' lines by entry: a line at column 0 that names a folder (`src/envs/`) starts that
    folder's entry, its indented lines continue it; the other column-0 lines (`src/train.py ...`) are "top"."""
    entries, current = {}, None
    for block in re.findall(r"```\n(.*?)```", text, re.S):
        for line in block.splitlines():
            if line and not line[0].isspace():
                head = line.split()[0]
                current = head if head.endswith("/") else "top"
            if current:
                entries.setdefault(current, []).append(line)
    return {k: "\n".join(v) for k, v in entries.items()}


def unnamed(root: Path, text: str) -> list:
    entries = layout_entries(text)
    missing = []
    for base in ("src", "tools"):
        for f in sorted((root / base).rglob("*")):
            if f.suffix not in KINDS or f.name == "__init__.py" or "__pycache__" in f.parts:
                continue
            rel = f.relative_to(root)
            if base == "src" and len(rel.parts) == 2:  # src/train.py: named with its path
                named = str(rel) in entries.get("top", "")
            else:  # named in its folder's entry (src/envs/...), or anywhere in tools/'s
                entry = entries.get("tools/" if base == "tools" else f"{rel.parts[0]}/{rel.parts[1]}/", "")
                named = re.search(rf"(?<![\w.]){re.escape(f.stem)}(\.py|\.sh|\.yaml|,)", entry) is not None
            if not named:
                missing.append(str(rel))
    return missing


def test_the_layout_names_every_module_in_its_folder():
    assert unnamed(ROOT, (ROOT / "docs/layout.md").read_text()) == []


def test_a_module_left_out_or_named_in_another_folder_is_found(tmp_path):
    for path in ("src/train.py", "src/envs/base.py", "src/envs/procgen.py", "src/algos/base.py", "tools/sweep.py",
                 "tools/benchmarks/loop.py"):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("")
    text = ("```\nsrc/train.py   the CLI\nsrc/envs/      base.py (VecEnv), procgen.py\n"
            "src/algos/     ppo.py\ntools/\n  sweep.py    sweeps\n  benchmarks/loop.py   the loop\n```\n")
    assert unnamed(tmp_path, text) == ["src/algos/base.py"]  # base.py is named, but in src/envs/'s entry
    assert unnamed(tmp_path, text.replace("benchmarks/loop.py", "benchmarks/")) == ["src/algos/base.py",
                                                                                   "tools/benchmarks/loop.py"]


def test_the_license_and_the_citation_file_name_the_project_and_the_paper():
    import tomllib

    import yaml

    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"] == "MIT"
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    paper = cff["preferred-citation"]
    assert cff["license"] == "MIT" and paper["year"] == 2020
    assert paper["title"] == "Dynamic Value Estimation for Single-Task Multi-Scene Reinforcement Learning"
    assert [a["family-names"] for a in paper["authors"]] == ["Singh", "Zheng"]
