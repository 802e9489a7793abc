"""The layout rules the package keeps: the product never imports the lab, no import cycles, short files.

Imports are read from the source (deferred ones inside functions included), so a cycle
hidden behind a function-level import still counts.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"colmap_autocal": ROOT / "colmap_autocal", "colmap_autocal_cli": ROOT / "cli" / "colmap_autocal_cli"}
LAB = "colmap_autocal.testing"
MAX_LINES = 500
ONE_JOB = "one job"  # what a longer product module's docstring says to explain its length


def module_files() -> dict[str, Path]:
    modules = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``path`` imports (the longest known prefix of each imported name)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def graph() -> dict[str, set[str]]:
    modules = module_files()
    # A package's __init__ re-exports; importing a submodule runs its parents' __init__ too,
    # which the graph does not model: only module-to-module imports are edges.
    return {name: imports_of(path, modules) - {name} for name, path in modules.items()}


def is_product(name: str) -> bool:
    return not (name == LAB or name.startswith(LAB + "."))


def test_the_product_never_imports_the_lab():
    offenders = {name: sorted(t for t in targets if not is_product(t))
                 for name, targets in graph().items() if is_product(name)}
    assert not {k: v for k, v in offenders.items() if v}


def test_no_import_cycle_between_modules():
    edges = graph()
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, path: list[str]) -> bool:
        state[node] = 1
        for target in sorted(edges.get(node, ())):
            if state.get(target) == 1:
                cycle.extend(path[path.index(target):] + [node, target] if target in path else [node, target])
                return True
            if state.get(target) is None and visit(target, path + [node]):
                return True
        state[node] = 2
        return False

    for name in sorted(edges):
        if state.get(name) is None and visit(name, []):
            break
    assert not cycle, " -> ".join(cycle)


def test_product_modules_are_short_or_say_why():
    long = []
    for name, path in module_files().items():
        if not is_product(name):
            continue
        lines = len(path.read_text().splitlines())
        docstring = ast.get_docstring(ast.parse(path.read_text())) or ""
        if lines > MAX_LINES and ONE_JOB not in docstring.lower():
            long.append(f"{name}: {lines} lines")
    assert not long
