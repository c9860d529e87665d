"""The import graph of src/ (every import, at the top of a file or inside a function): no cycles,
and each layer imports only from the layers below it (docs/layout.md). No file outside the table
of algorithm facts (src/config/algorithms.py) compares an algorithm's name. An import inside a
function says why it is there. The test files have distinct names (pytest imports them by name)."""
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
    {"src.sweep"},
    {"src.analysis"},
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


def test_a_tool_imports_no_other_tool():
    """Tools share code through src/ (and tools/cli.py, the command-line helpers); within
    tools/benchmarks/ the loop benchmark and the learning check's paths are that package's own."""
    hits = []
    for p in (ROOT / "tools").rglob("*.py"):
        own = "tools.benchmarks" if p.parent.name == "benchmarks" else None
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):  # `from tools import x` imports tools.x
                names = [f"tools.{a.name}" for a in node.names] if node.module == "tools" else [node.module or ""]
            else:
                names = []
            for name in names:
                if name.startswith("tools") and name != "tools.cli" and not \
                        (name == "tools.benchmarks.loop" or (own and name.startswith(own))):
                    hits.append(f"{p.relative_to(ROOT)}: {name}")
    assert not hits, hits


_FAMILY_NAMES = "procgen|multiscene|navigation"
_FAMILY_LITERAL = re.compile(rf"""(==|!=|\bin\b|\bnot in\b)\s*[(\[{{]?\s*["']({_FAMILY_NAMES})["']|["']({_FAMILY_NAMES})["']\s*(==|!=)""")
_FAMILY_FIELD = re.compile(r"""(env\.name|["']env_family["']\)?)\s*(==|!=|\bin\b|\bnot in\b)|(==|!=)\s*\S*env\.name\b""")


def _compares_family(line: str) -> bool:
    return bool(_FAMILY_LITERAL.search(line) or _FAMILY_FIELD.search(line))


def test_no_env_family_name_is_compared_outside_the_table():
    """A family's facts are asked of src/config/families.py: no file compares env.name (or a run's
    env_family tag) or a family's name, so adding a family is one module and one table entry."""
    table = ROOT / "src" / "config" / "families.py"
    hits = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for base in ("src", "tools") for p in (ROOT / base).rglob("*.py")
            if p != table for n, line in enumerate(p.read_text().splitlines(), 1)
            if _compares_family(line)]
    assert not hits, hits


def test_the_family_pattern_catches_each_form_of_comparison():
    """The check above is no check if its patterns miss: each form a comparison takes is caught."""
    caught = ['if cfg.env.name == x:', 'x if env.name != "procgen" else y', 'if family in ("multiscene", "b"):',
              'r["tags"].get("env_family") == "navigation"', '"navigation" == family', 'if name not in ["procgen"]:',
              'if other == cfg.env.name:']
    passed = ['spec = family_spec(cfg)', 'tags = {"env_family": cfg.env.name}', 'name: str = "procgen"']
    assert all(_compares_family(c) for c in caught)
    assert not any(_compares_family(c) for c in passed)


def _unexplained_lazy_imports(path: Path) -> list:
    """The imports inside functions of `path` with no comment on their lines or on the line above
    their block (a run of adjacent import statements)."""
    lines = path.read_text().splitlines()
    out = []
    for fn in ast.walk(ast.parse("\n".join(lines))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            for body in (getattr(node, f, None) for f in ("body", "orelse", "finalbody")):
                if not isinstance(body, list):
                    continue
                block = []
                for stmt in body + [None]:
                    if isinstance(stmt, (ast.Import, ast.ImportFrom)):
                        block.append(stmt)
                        continue
                    if block:
                        first, last = block[0].lineno, block[-1].end_lineno
                        said = lines[first - 2].strip().startswith("#") or any(
                            "#" in line for line in lines[first - 1:last])
                        if not said:
                            out.append(f"{path.relative_to(ROOT)}:{first}: {lines[first - 1].strip()}")
                    block = []
    return sorted(set(out))


def test_an_import_inside_a_function_says_why():
    """Imports sit at the top of a file. One inside a function (lazy, so that a one-line error or
    --help comes before torch, Lightning or MLflow load; or an optional dependency) says so in a
    comment on its block."""
    unexplained = [hit for base in ("src", "tools") for p in sorted((ROOT / base).rglob("*.py"))
                   for hit in _unexplained_lazy_imports(p)]
    assert not unexplained, unexplained


def test_test_files_have_distinct_names():
    """tests/ has no packages, so pytest imports each test file by its basename: two files of one
    name in different folders stop the whole collection ("import file mismatch")."""
    names = [p.name for p in (ROOT / "tests").rglob("test_*.py")]
    assert not sorted({n for n in names if names.count(n) > 1})


def _all_names(tree: ast.Module) -> list:
    """The strings of a module's `__all__` (listing a name there hands it on, too)."""
    return [e.value for node in tree.body if isinstance(node, ast.Assign)
            and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets)
            for e in getattr(node.value, "elts", []) if isinstance(e, ast.Constant)]


def _unused_project_imports(path: Path) -> list:
    """Names a file imports from src/ or tools/ and never uses, or lists in `__all__`: re-exports
    (a second import path for one name)."""
    tree = ast.parse(path.read_text())
    used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}  # `ns.x` too: its `ns` is a Name
    listed, out = set(_all_names(tree)), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("src", "tools"):
            out += [f"{path.relative_to(ROOT)}:{node.lineno}: {a.name}" for a in node.names
                    if (a.asname or a.name) not in used or (a.asname or a.name) in listed]
    return out


def test_every_name_has_one_import_path():
    """No module imports a project name only to hand it on (a re-export, or `import *`): each name
    is imported from the module that defines it."""
    files = [p for base in ("src", "tools") for p in sorted((ROOT / base).rglob("*.py"))]
    stars = [f"{p.relative_to(ROOT)}" for p in files if re.search(r"^\s*from \S+ import \*", p.read_text(), re.M)]
    assert not stars, stars
    unused = [hit for p in files for hit in _unused_project_imports(p)]
    assert not unused, unused
