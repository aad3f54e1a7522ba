"""The package's architecture, checked: no import cycle among its modules, and a lower layer never
imports a higher one (imports inside functions count: they are dependencies all the same)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mocpp_app"

# Lower number = lower layer. A module's layer is that of its longest matching prefix.
LAYERS = {
    "mocpp_app": 0,  # errors, settings, the package itself
    "mocpp_app.geometry": 1,
    "mocpp_app.coverage": 2,
    "mocpp_app.energy": 3,
    "mocpp_app.indicators": 3,
    "mocpp_app.problem": 3,
    "mocpp_app.planners": 4,
    "mocpp_app.planners.runner": 5,
    "mocpp_app.runs": 5,
    "mocpp_app.missions": 6,
    "mocpp_app.analysis": 6,
    "mocpp_app.app": 7,
    "mocpp_app.commands": 8,
    "mocpp_app.bench": 8,
    "mocpp_app.cli": 9,
    "mocpp_app.__main__": 10,
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> int:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[best]


def import_graph() -> dict[str, set[str]]:
    """module -> the package's modules it imports (absolute and relative, at any depth)."""
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                deps.add(base)
                deps.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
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
                    found.append(sorted(component))
    return found


def test_the_checks_find_a_cycle_and_a_layer_violation():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert layer("mocpp_app.planners.runner") == 5 and layer("mocpp_app.planners.nsga2") == 4
    assert layer("mocpp_app.geometry.grid") < layer("mocpp_app.coverage.raster")


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def test_no_lower_layer_imports_a_higher_one():
    graph = import_graph()
    assert len(graph) > 50  # the walk found the package
    wrong = sorted(
        f"{mod} (layer {layer(mod)}) imports {dep} (layer {layer(dep)})"
        for mod, deps in graph.items()
        for dep in deps
        if layer(dep) > layer(mod)
    )
    assert wrong == []


@pytest.mark.parametrize("module", ["mocpp_app.geometry.grid", "mocpp_app.planners.circling"])
def test_known_dependencies_are_seen(module):
    graph = import_graph()
    expected = {"mocpp_app.geometry.grid": "mocpp_app.geometry.raycast"}
    assert expected.get(module, "mocpp_app.planners.sweeps") in graph[module]
