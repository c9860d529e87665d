"""Mutation testing of the core modules: mutmut 3.10, patched for our layout (a package named `src`).

    python -m tools.quality.mutation                  # = mutmut run --max-children 1 (config: [tool.mutmut] in pyproject.toml)
    python -m tools.quality.mutation results          # any other mutmut sub-command, e.g. show <mutant>, browse
    python -m tools.quality.mutation run "src.losses.x_normalize*"   # only some mutants
    python -m tools.quality.mutation report OUT_DIR   # OUT_DIR/summary.md + OUT_DIR/<module>.survivors.txt (diffs)

Why not plain `mutmut run`: our package is literally named `src` and the code imports `src.losses`
etc. mutmut 3 assumes `src/` is a source root (a "src layout") and names mutants without the prefix
(`losses.x_normalize__mutmut_1`), while at run time the trampolines see `__module__ == "src.losses"`.
Unpatched, the stats run dies on mutmut's assertion "Module name starts with `src.`" and, were that
skipped, no mutant would ever be activated (every mutant would "survive"). So, before handing over
to mutmut's CLI, this module:

1. names mutants by their real module path (`src.losses.x_normalize__mutmut_1`), not stripping `src.`;
2. drops the `src.` assertion from mutmut.stats.record_trampoline_hit (same function object, new code,
   so the reference the trampolines imported sees it too);
3. keeps `mutants/src` itself off sys.path (only `mutants/` goes on it), so our modules cannot shadow
   top-level modules as `config`, `data`, `metrics`, ... ;
4. checks that `import src` resolves to the mutated copy under mutants/ (the venv's editable install
   of the package points at the main checkout; running the tests against it would silently test the
   wrong code);
5. mutates functions decorated with `@torch.no_grad()` too. mutmut skips every decorated function
   but @staticmethod/@classmethod, which would leave out returns.gae, RolloutDataModule.collect,
   true_values.sample_on_policy / monte_carlo_q, evaluation.run_episodes and KLCallback.measure.
   torch.no_grad() is a plain context decorator without arguments, so keeping it on the trampoline
   (mutmut keeps a function's decorators there and on every copy) is safe.

Mutants run in forked children of this process (process_isolation = "fork"), so the patches hold there.
"""
from __future__ import annotations

import importlib.util
import inspect
import json
import os
import sys
import textwrap
from collections import Counter
from pathlib import Path

try:  # an optional dependency (the [mutation] extra): without it, one line and exit 2
    import mutmut
    import mutmut.__main__ as mutmut_main
    import mutmut.mutation.file_mutation as file_mutation
    import mutmut.stats as stats
    import mutmut.utils.file_utils as file_utils
    import mutmut.utils.format_utils as format_utils
    import mutmut.workers.spawn_worker as spawn_worker
    from mutmut.__main__ import cli
    from mutmut.configuration import get_mutants_dir
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.mutation.file_mutation import MutationVisitor
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.file_utils import walk_mutatable_files
    from mutmut.utils.format_utils import mangled_name_from_mutant_name
except ImportError:
    print("error: python -m tools.quality.mutation needs mutmut 3.10.0: pip install -e '.[mutation]'", file=sys.stderr)
    sys.exit(2)

EXPECTED_MUTMUT = "3.10.0"
DEFAULT_ARGS = ["run", "--max-children", "1"]  # one worker: the machine is shared


def _get_mutant_name(relative_source_path: Path, mutant_method_name: str) -> str:
    """mutmut.utils.format_utils.get_mutant_name without `strip_prefix(module_name, prefix="src.")`."""
    module_name = str(relative_source_path)[: -len(relative_source_path.suffix)].replace(os.sep, ".")
    return f"{module_name}.{mutant_method_name}".replace(".__init__.", ".")


def _drop_src_assertion() -> None:
    func = stats.record_trampoline_hit
    source = textwrap.dedent(inspect.getsource(func))
    lines = source.splitlines(keepends=True)
    kept = [line for line in lines if not (line.strip().startswith("assert") and '"src."' in line)]
    if len(kept) != len(lines) - 1:
        raise SystemExit(f"tools.quality.mutation: cannot find the `src.` assertion in record_trampoline_hit (mutmut {mutmut.__version__})")
    namespace: dict = {}
    exec(compile("".join(kept), inspect.getsourcefile(func), "exec"), stats.__dict__, namespace)
    func.__code__ = namespace[func.__name__].__code__


def _mutate_no_grad_functions() -> None:
    func = MutationVisitor._skip_node_and_children
    lines = textwrap.dedent(inspect.getsource(func)).splitlines(keepends=True)
    rule = [i for i, line in enumerate(lines) if line.strip() == "if isinstance(node, cst.FunctionDef) and len(node.decorators):"]
    if len(rule) != 1:
        raise SystemExit(f"tools.quality.mutation: cannot find the decorator rule in MutationVisitor (mutmut {mutmut.__version__})")
    indent = lines[rule[0]][: len(lines[rule[0]]) - len(lines[rule[0]].lstrip())]
    lines[rule[0]:rule[0]] = [
        f"{indent}if isinstance(node, cst.FunctionDef) and node.decorators and all(m.matches(d.decorator, "
        "m.Call(func=m.Attribute(value=m.Name('torch'), attr=m.Name('no_grad')), args=[])) for d in node.decorators):\n",
        f"{indent}    return False\n",
    ]
    source = "".join(lines)
    namespace: dict = {}
    exec(compile(source, inspect.getsourcefile(func), "exec"), file_mutation.__dict__, namespace)
    func.__code__ = namespace[func.__name__].__code__


def _patch_source_paths() -> None:
    # in place: mutated_source_paths / setup_source_paths read the module global
    file_utils.SOURCE_CODE_PATHS[:] = [p for p in file_utils.SOURCE_CODE_PATHS if p != Path("src")]
    original_setup = file_utils.setup_source_paths

    def setup_source_paths() -> None:
        original_setup()
        mutants_dir = (Path.cwd() / file_utils.get_mutants_dir()).resolve()
        spec = importlib.util.find_spec("src")
        origin = Path(spec.origin).resolve() if spec and spec.origin else None
        if origin is None or mutants_dir not in origin.parents:
            raise SystemExit(f"tools.quality.mutation: `import src` would load {origin}, not the mutated copy in {mutants_dir}")

    file_utils.setup_source_paths = setup_source_paths
    mutmut_main.setup_source_paths = setup_source_paths
    spawn_worker.setup_source_paths = setup_source_paths


def patch_mutmut() -> None:
    if mutmut.__version__ != EXPECTED_MUTMUT:
        raise SystemExit(f"tools.quality.mutation patches mutmut {EXPECTED_MUTMUT}; found {mutmut.__version__}")
    for module in (format_utils, mutmut_main, file_mutation):
        module.get_mutant_name = _get_mutant_name
    _drop_src_assertion()
    _patch_source_paths()
    _mutate_no_grad_functions()


def report(out_dir: Path) -> None:
    """Per module: mutant counts by status and scores (summary.md); survivors' diffs (<module>.survivors.txt)."""
    mutants_dir = get_mutants_dir()
    stats = json.loads((mutants_dir / "mutmut-stats.json").read_text())
    tests_by_function = stats["tests_by_mangled_function_name"]
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, totals = [], Counter()
    for path in sorted(walk_mutatable_files()):
        meta = json.loads((mutants_dir / f"{path}.meta").read_text())
        module = str(path)[: -len(".py")].replace(os.sep, ".")
        status = {k: status_by_exit_code[v] for k, v in meta["exit_code_by_key"].items()}
        counts = Counter(status.values())
        durations = [meta["durations_by_key"][k] for k, s in status.items() if s != "no tests" and k in meta["durations_by_key"]]
        test_files = sorted({t.split("::")[0] for f, ts in tests_by_function.items() if f.startswith(module + ".") for t in ts})
        total, no_tests, killed = len(status), counts["no tests"], counts["killed"]
        other = total - killed - no_tests - counts["survived"] - counts["timeout"] - counts["suspicious"]
        rows.append((str(path), total, killed, counts["survived"], counts["timeout"], counts["suspicious"], no_tests, other,
                     f"{killed / (total - no_tests):.1%}" if total > no_tests else "n/a",
                     f"{killed / total:.1%}" if total else "n/a",
                     f"{sum(durations) / len(durations):.2f}" if durations else "-", f"{sum(durations):.0f}",
                     ", ".join(test_files) or "(none)"))
        totals.update(counts)
        totals["total"] += total
        totals["seconds"] += sum(durations)
        no_tests_by_function = Counter(mangled_name_from_mutant_name(k).rpartition(".")[2] for k, s in status.items() if s == "no tests")
        lines = [f"# {path}: {total} mutants, {killed} killed, {counts['survived']} survived, "
                 f"{counts['timeout']} timeout, {counts['suspicious']} suspicious, {no_tests} no tests", ""]
        lines += ["## functions without any selected test (mutant count)", ""]
        lines += [f"  {name}: {n}" for name, n in sorted(no_tests_by_function.items())] or ["  (none)"]
        lines.append("")
        for key, s in status.items():
            if s in ("survived", "timeout", "suspicious", "segfault"):
                line = meta["source_span_by_key"].get(key, [None])[0]
                tests = tests_by_function.get(mangled_name_from_mutant_name(key), [])
                lines += [f"## {key}: {s} (line {line}; {len(tests)} tests ran)", get_diff_for_mutant(key, path=path), ""]
        (out_dir / f"{module}.survivors.txt").write_text("\n".join(lines) + "\n")
    header = ("| module | mutants | killed | survived | timeout | suspicious | no tests | other | "
              "killed/(total-no tests) | killed/total | s per tested mutant | s total | test files that reached it |")
    md = [header, "|" + "---|" * (header.count("|") - 1)]
    md += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    t, k, n = totals["total"], totals["killed"], totals["no tests"]
    md.append(f"| **all** | {t} | {k} | {totals['survived']} | {totals['timeout']} | {totals['suspicious']} | {n} | "
              f"{t - k - n - totals['survived'] - totals['timeout'] - totals['suspicious']} | "
              f"{k / max(t - n, 1):.1%} | {k / max(t, 1):.1%} | | {totals['seconds']:.0f} | |")
    (out_dir / "summary.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv) or DEFAULT_ARGS
    patch_mutmut()
    if argv[0] == "report":
        report(Path(argv[1] if len(argv) > 1 else "mutation-report"))
        return
    cli.main(args=argv, prog_name="python -m tools.quality.mutation")


if __name__ == "__main__":
    main()
