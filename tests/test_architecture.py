"""The package's dependency rules (docs/architecture.md), read from its source: every import, also the ones
inside functions, is an edge between modules."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import calibrefine_cli

PACKAGE = Path(calibrefine_cli.__file__).parent

# the algorithms: arrays and dataclasses in, dataclasses out
ALGORITHMS = {"detect", "match", "geometry", "refine", "learning"}
# what an algorithm never imports
ABOVE_ALGORITHMS = {"truth", "sim", "pipeline", "report", "cli", "batch"}
# the base layers and what each may import (the package root holds only __version__)
BASE = {
    "errors": set(),
    "config": {"errors"},
    "io": {"errors", "config", ""},
    "geometry": {"errors", "config"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (anywhere in its body)."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for module, path in paths.items():
        graph[module]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("calibrefine_cli"):
                for alias in node.names:
                    child = f"{node.module}.{alias.name}"
                    graph[module].add(child if child in paths else node.module)
            elif isinstance(node, ast.Import):
                graph[module].update(a.name for a in node.names if a.name.startswith("calibrefine_cli"))
    return graph


def layer(module: str) -> str:
    """The top-level part of the package a module belongs to ("" for the package root)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph.get(node, ()):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in list(graph):
        if node not in index:
            visit(node)
    return found


def forbidden_edges(graph: dict[str, set[str]]) -> list[str]:
    problems = []
    for module, targets in graph.items():
        source = layer(module)
        for target in targets:
            destination = layer(target)
            if destination == source:
                continue
            if source in ALGORITHMS and destination in ABOVE_ALGORITHMS:
                problems.append(f"{module} -> {target} (an algorithm imports {destination}/)")
            if source in BASE and destination not in BASE[source]:
                problems.append(f"{module} -> {target} ({source} imports a layer above it)")
    return sorted(problems)


def test_the_package_has_no_import_circle() -> None:
    assert cycles(import_graph()) == []


def test_no_module_imports_a_layer_it_must_not() -> None:
    assert forbidden_edges(import_graph()) == []


def test_the_checks_see_a_forbidden_edge_and_a_circle() -> None:
    graph = {
        "calibrefine_cli.match.run": {"calibrefine_cli.truth.evaluate"},
        "calibrefine_cli.truth.evaluate": {"calibrefine_cli.match.run"},
        "calibrefine_cli.io.extract": {"calibrefine_cli.pipeline.run"},
    }
    assert cycles(graph) == [["calibrefine_cli.match.run", "calibrefine_cli.truth.evaluate"]]
    assert forbidden_edges(graph) == [
        "calibrefine_cli.io.extract -> calibrefine_cli.pipeline.run (io imports a layer above it)",
        "calibrefine_cli.match.run -> calibrefine_cli.truth.evaluate (an algorithm imports truth/)",
    ]


MAX_FUNCTION_LINES = 80


def test_no_function_is_longer_than_80_lines() -> None:
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []
