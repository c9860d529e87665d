"""The import graph of src/ (every import, at the top of a file or inside a function): no cycles,
and each layer imports only from the layers below it (docs/layout.md). No file outside the table
of algorithm facts (src/config/algorithms.py) compares an algorithm's name."""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Layer of each top-level part of src, bottom first; a module may import its own layer or lower ones.
LAYERS = [
    {"src.errors", "src.machine", "src.precision"},
    {"src.config"},
    {"src.runtime", "src.stats"},
    {"src.envs"},
    {"src.models"},
    {"src.rollout"},
    {"src.algos"},
    {"src.diagnostics"},
    {"src.run", "src.sweep_cell"},
    {"src.train", "src.evaluate", "src.cli"},
    {"src.analysis"},
    {"src.sweep"},
]


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("src")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("src") and not node.level:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def graph() -> dict:
    modules = {_module(p): p for p in (ROOT / "src").rglob("*.py")}
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}


def _layer(module: str) -> int:
    for k, names in enumerate(LAYERS):
        if any(module == n or module.startswith(n + ".") for n in names):
            return k
    raise AssertionError(f"{module} is in no layer of tests/test_layers.py")


def test_every_import_points_to_its_own_layer_or_below():
    upward = [f"{m} -> {i}" for m, deps in graph().items() for i in deps
              if i != "src" and _layer(i) > _layer(m)]
    assert not upward, upward


def test_the_module_graph_has_no_cycles():
    g, state, cycles = graph(), {}, []

    def visit(m, path):
        state[m] = "open"
        for d in sorted(g[m]):
            if state.get(d) == "open":
                cycles.append(path[path.index(d):] + [d] if d in path else [m, d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = "done"

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_no_algorithm_name_is_compared_outside_the_table():
    names = "ppo|a2c|a3c|savn"
    pattern = re.compile(rf"""(==|!=|\bin\b|\bnot in\b)\s*[(\[{{]?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    table = ROOT / "src" / "config" / "algorithms.py"
    hits = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for base in ("src", "tools") for p in (ROOT / base).rglob("*.py")
            if p != table for n, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, hits
