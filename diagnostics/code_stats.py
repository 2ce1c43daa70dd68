"""Layout measurements of the package, read from the code (issue #30's before / after numbers).

Prints, for every ``.py`` file under the package folder:

* the files over ``--max-file-lines`` lines (default 800);
* the functions and methods over ``--max-function-lines`` lines (default 120), counted from the
  ``def`` line to the function's last line (docstring and comments included, decorators not);
* the number of function-local imports (``import`` statements inside a function body), per file
  and in total;
* the module-level import cycles among the package's modules: strongly connected components of
  the graph "module A imports module B at import time" (statements outside functions, except
  those under ``if TYPE_CHECKING:``). ``from pkg.mod import name`` is an edge to ``pkg.mod.name``
  when that is a module, else to ``pkg.mod``; parent packages are not edges (importing
  ``a.b.c`` runs ``a/__init__`` first, but that is not a cycle of the design).

Run from the repository root::

    python diagnostics/code_stats.py                # the report
    python diagnostics/code_stats.py --json         # the same numbers as JSON
    python diagnostics/code_stats.py --exclude torchrl_goalplan/data
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of ``path`` (a file under ``root``'s parent)."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def functions(tree: ast.AST) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, length)`` of every function and method in ``tree``."""
    found: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = f"{prefix}{child.name}"
                found.append((name, child.lineno, child.end_lineno - child.lineno + 1))
                visit(child, f"{name}.<locals>.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def local_imports(tree: ast.AST) -> int:
    """Number of ``import`` / ``from ... import`` statements inside function bodies."""

    def visit(node: ast.AST, in_function: bool) -> int:
        count = 0
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                count += in_function
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            count += visit(child, inner)
        return count

    return visit(tree, False)


def _is_type_checking(test: ast.expr) -> bool:
    """Whether an ``if`` test is ``TYPE_CHECKING`` / ``typing.TYPE_CHECKING``."""
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def module_imports(tree: ast.Module, name: str, is_package: bool) -> list[tuple[str, list[str]]]:
    """Import-time imports of a module: ``(module, [names])`` per statement, relative resolved."""
    found: list[tuple[str, list[str]]] = []

    def visit(stmts: list[ast.stmt]) -> None:
        for stmt in stmts:
            if isinstance(stmt, ast.Import):
                found.extend((alias.name, []) for alias in stmt.names)
            elif isinstance(stmt, ast.ImportFrom):
                base = stmt.module or ""
                if stmt.level:
                    parts = name.split(".")
                    keep = len(parts) - stmt.level + (1 if is_package else 0)
                    base = ".".join(parts[:keep] + ([base] if base else []))
                found.append((base, [alias.name for alias in stmt.names]))
            elif isinstance(stmt, ast.If):
                if not _is_type_checking(stmt.test):
                    visit(stmt.body)
                visit(stmt.orelse)
            elif isinstance(stmt, ast.Try):
                visit(stmt.body)
                for handler in stmt.handlers:
                    visit(handler.body)
                visit(stmt.orelse)
                visit(stmt.finalbody)
            elif isinstance(stmt, ast.With):
                visit(stmt.body)

    visit(tree.body)
    return found


def import_graph(trees: dict[str, tuple[ast.Module, bool]], package: str) -> dict[str, set[str]]:
    """Edges module -> package modules it imports at import time."""
    graph: dict[str, set[str]] = {name: set() for name in trees}
    for name, (tree, is_package) in trees.items():
        for target, names in module_imports(tree, name, is_package):
            if not (target == package or target.startswith(package + ".")):
                continue
            subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in trees]
            for dest in subs or ([target] if target in trees else []):
                if dest != name:
                    graph[name].add(dest)
            if subs and len(subs) < len(names) and target in trees and target != name:
                graph[name].add(target)  # names that are not modules come from target itself
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    result: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            advanced = False
            for succ in successors:
                if succ not in index:
                    index[succ] = low[succ] = counter
                    counter += 1
                    stack.append(succ)
                    on_stack.add(succ)
                    work.append((succ, iter(sorted(graph[succ]))))
                    advanced = True
                    break
                if succ in on_stack:
                    low[node] = min(low[node], index[succ])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    result.append(sorted(component))
    return sorted(result)


def collect(
    root: Path, excludes: list[Path], max_file: int, max_function: int
) -> dict[str, object]:
    """All the measurements of the package folder ``root``."""
    files = sorted(
        p
        for p in root.rglob("*.py")
        if not any(p == e or e in p.parents for e in excludes) and "__pycache__" not in p.parts
    )
    all_files = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    trees = {}
    for path in all_files:
        tree = ast.parse(path.read_text(), filename=str(path))
        trees[module_name(path, root)] = (tree, path.name == "__init__.py")
    long_files, long_functions, imports = [], [], {}
    for path in files:
        rel = path.as_posix()
        text = path.read_text()
        lines = text.count("\n") + (not text.endswith("\n") and bool(text))
        if lines > max_file:
            long_files.append({"file": rel, "lines": lines})
        tree = trees[module_name(path, root)][0]
        for name, line, length in functions(tree):
            if length > max_function:
                long_functions.append(
                    {"file": rel, "function": name, "line": line, "lines": length}
                )
        count = local_imports(tree)
        if count:
            imports[rel] = count
    graph = import_graph(trees, root.name)
    return {
        "files": len(files),
        "max_file_lines": max_file,
        "max_function_lines": max_function,
        "long_files": sorted(long_files, key=lambda d: -d["lines"]),
        "long_functions": sorted(long_functions, key=lambda d: -d["lines"]),
        "local_imports_total": sum(imports.values()),
        "local_imports": dict(sorted(imports.items(), key=lambda kv: -kv[1])),
        "import_cycles": cycles(graph),
    }


def report(stats: dict[str, object]) -> str:
    """The measurements as text."""
    out = [f"{stats['files']} files"]
    out.append(f"\nfiles over {stats['max_file_lines']} lines: {len(stats['long_files'])}")
    out += [f"  {d['lines']:5d}  {d['file']}" for d in stats["long_files"]]
    out.append(
        f"\nfunctions over {stats['max_function_lines']} lines: {len(stats['long_functions'])}"
    )
    out += [
        f"  {d['lines']:5d}  {d['file']}:{d['line']}  {d['function']}"
        for d in stats["long_functions"]
    ]
    out.append(f"\nfunction-local imports: {stats['local_imports_total']}")
    out += [f"  {n:5d}  {f}" for f, n in stats["local_imports"].items()]
    out.append(f"\nmodule-level import cycles: {len(stats['import_cycles'])}")
    out += ["  " + " <-> ".join(c) for c in stats["import_cycles"]]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--package", default="torchrl_goalplan", help="package folder")
    parser.add_argument(
        "--exclude", action="append", default=[], help="file or folder left out (repeatable)"
    )
    parser.add_argument("--max-file-lines", type=int, default=800)
    parser.add_argument("--max-function-lines", type=int, default=120)
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = parser.parse_args(argv)
    root = Path(args.package)
    if not root.is_dir():
        parser.error(f"{root} is not a folder (run from the repository root)")
    stats = collect(
        root, [Path(e) for e in args.exclude], args.max_file_lines, args.max_function_lines
    )
    print(json.dumps(stats, indent=2) if args.json else report(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
