"""The package's layers import one way, without cycles (docs/architecture.md)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "torchrl_goalplan"

#: layer -> the package layers its modules may import at module level
ALLOWED = {
    "_sampling": set(),
    "_deprecation": set(),
    "compat": set(),
    "training": set(),
    "runs": set(),
    "distributed": {"training"},
    "envs": {"_sampling"},
    "agents": {"training"},
    "data": {"agents", "envs", "compat", "_sampling", "training"},
    "modules": {"_sampling", "distributed"},
    "objectives": {"modules", "_sampling"},
    "planners": {"_sampling"},
    "reanalysis": {"planners", "_sampling"},
    "recipes": {
        "_deprecation",
        "_sampling",
        "compat",
        "data",
        "distributed",
        "envs",
        "modules",
        "objectives",
        "planners",
        "reanalysis",
        "runs",
        "training",
    },  # fmt: skip
    "cli": {"recipes", "runs", "training", "data", "envs", "compat"},
    "__main__": {"cli"},
    "__init__": set(),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _module_level_imports(path: Path) -> set[str]:
    """``torchrl_goalplan`` modules imported at the top level of ``path`` (not in functions)."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("torchrl_goalplan")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            if mod.startswith("torchrl_goalplan"):
                out.add(mod)
                # "from pkg import submodule" imports the submodule too
                out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        graph[name] = {m for m in _module_level_imports(path) if m in modules and m != name}
    return graph


def test_layers_import_only_the_layers_above_them():
    wrong = []
    for module, imports in _graph().items():
        layer = module.split(".")[1] if "." in module else "__init__"
        for imported in imports:
            other = imported.split(".")[1]
            if other != layer and other not in ALLOWED.get(layer, set()):
                wrong.append(f"{module} imports {imported} ({layer} -> {other})")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_cycles_between_modules():
    """Module-level imports form a DAG (a package ``__init__`` re-exporting its submodules is
    not a cycle: the edge from a submodule to its own package is left out)."""
    graph = _graph()
    for module, imports in graph.items():  # drop "submodule -> its parent package" edges
        graph[module] = {m for m in imports if not module.startswith(m + ".")}
    done: set[str] = set()
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt in stack:
                cycles.append(" -> ".join([*stack[stack.index(nxt) :], nxt]))
            elif nxt not in done:
                visit(nxt, stack)
        stack.pop()
        done.add(node)

    for node in sorted(graph):
        if node not in done:
            visit(node, [])
    assert not cycles, "\n".join(cycles)


def test_no_product_module_is_named_like_a_test():
    """pytest would collect a ``test_*.py`` module of the package as a test file."""
    assert not [p for p in ROOT.rglob("test_*.py")]
