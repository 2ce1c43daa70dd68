"""Check the package's layout rules: no module-level import cycle, no file or function too long.

Reads the sources with :mod:`ast` only (nothing is imported). An import at a module's top level
(inside ``try`` / ``if`` blocks too, but not under ``if TYPE_CHECKING``) is an edge from the
module to the ``torchrl_goalplan`` module it names, and to that module's parent packages, which
Python imports first. A cycle among those edges is reported with its modules; so are files over
``--max-file-lines`` lines and functions over ``--max-function-lines`` lines (decorators,
signature and docstring included).

    python diagnostics/check_imports.py                  # the whole package
    python diagnostics/check_imports.py --under torchrl_goalplan/data

Exit status 1 when anything is reported.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "torchrl_goalplan"


def module_files(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    out = {}
    for path in sorted((root / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _top_level(body: list[ast.stmt]) -> list[ast.stmt]:
    out = []
    for node in body:
        if isinstance(node, ast.If):
            if "TYPE_CHECKING" not in ast.unparse(node.test):
                out += _top_level(node.body + node.orelse)
        elif isinstance(node, ast.Try):
            out += _top_level(node.body + [s for h in node.handlers for s in h.body])
        else:
            out.append(node)
    return out


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package modules its top level imports (parent packages included)."""
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        deps: set[str | None] = set()
        for node in _top_level(ast.parse(path.read_text()).body):
            if isinstance(node, ast.Import):
                deps |= {
                    _resolve(a.name, modules) for a in node.names if a.name.startswith(PACKAGE)
                }
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = name.split(".") if is_package else name.split(".")[:-1]
                    parts = parts[: len(parts) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                if base.startswith(PACKAGE):
                    for alias in node.names:
                        full = f"{base}.{alias.name}"
                        deps.add(full if full in modules else _resolve(base, modules))
        edges = set()
        for dep in deps - {None, name}:
            parts = dep.split(".")
            edges |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        # a module's own parent packages are imported before it: not an edge of its own
        graph[name] = {
            d for d in edges if d in modules and d != name and not name.startswith(d + ".")
        }
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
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
                    out.append(sorted(component))
    return out


def long_code(paths: list[Path], max_file: int, max_function: int) -> list[str]:
    """Files over ``max_file`` lines and functions over ``max_function`` lines."""
    out = []
    for path in paths:
        text = path.read_text()
        rel = path.relative_to(ROOT)
        if len(text.splitlines()) > max_file:
            out.append(f"{rel}: {len(text.splitlines())} lines (> {max_file})")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                length = node.end_lineno - first + 1
                if length > max_function:
                    out.append(
                        f"{rel}:{node.lineno} {node.name}: {length} lines (> {max_function})"
                    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--under", default=PACKAGE, help="folder whose lengths are checked")
    parser.add_argument("--max-file-lines", type=int, default=800)
    parser.add_argument("--max-function-lines", type=int, default=120)
    args = parser.parse_args(argv)
    modules = module_files(ROOT)
    found = [f"import cycle: {' <-> '.join(c)}" for c in cycles(import_graph(modules))]
    under = (ROOT / args.under).resolve()
    paths = [p for p in modules.values() if p.resolve().is_relative_to(under)]
    found += long_code(paths, args.max_file_lines, args.max_function_lines)
    for line in found:
        print(line)
    print(f"{len(modules)} modules, {len(paths)} checked for length: {len(found)} problems")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
