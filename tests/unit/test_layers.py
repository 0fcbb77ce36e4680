"""The house's layers: no import circle between modules, and no import from a lower layer to a
higher one (imports inside functions included). The layer table below is the architecture; a
change that needs an upward import changes the table here, in review, or moves the code."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("launcher", "vehicle_agent", "netem", "schemas")
GENERATED = ("schemas/v2v/",)  # flatc output

# Top to bottom; a module may import its own group and any group below it. Longest prefix wins.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("launcher",),
    ("vehicle_agent.__main__", "vehicle_agent.cli"),
    ("vehicle_agent.runtime",),
    ("vehicle_agent.inbox", "vehicle_agent.peer_watch"),
    ("vehicle_agent.collaboration",),
    ("vehicle_agent.codec",),
    ("schemas",),
    ("vehicle_agent.stack",),
    ("vehicle_agent.clock", "vehicle_agent.schedule"),
    ("vehicle_agent.prediction",),
    ("vehicle_agent.perception",),
    ("vehicle_agent.scenario",),
    ("netem",),
    ("vehicle_agent",),  # the package face (vehicle_agent/__init__.py): sets numba's cache from `compiled`
    ("vehicle_agent.transport", "vehicle_agent.process", "vehicle_agent.compiled", "vehicle_agent.scipy_parts"),
    ("vehicle_agent.config",),
    ("vehicle_agent.typing",),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if not any(str(path.relative_to(ROOT)).startswith(g) for g in GENERATED):
                found[_module_name(path)] = path
    return found


def _imports(path: Path, module: str, known: set[str]) -> Iterator[str]:
    """The project modules `path` imports anywhere in its body (the longest known prefix of each name)."""
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # `from P import m` of a submodule m imports P.m; of a name defined in P, imports P
            names = [f"{prefix}.{alias.name}" if f"{prefix}.{alias.name}" in known else prefix for alias in node.names]
        for name in names:
            parts = name.split(".")
            for end in range(len(parts), 0, -1):
                candidate = ".".join(parts[:end])
                if candidate in known:
                    if candidate != module:
                        yield candidate
                    break


def _layer(module: str) -> int:
    best, best_len = -1, -1
    for index, group in enumerate(LAYERS):
        for prefix in group:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    if best < 0:
        raise AssertionError(f"module {module} is in no layer of LAYERS")
    return best


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    return {module: set(_imports(path, module, known)) for module, path in modules.items()}


def test_every_module_has_a_layer(graph: dict[str, set[str]]) -> None:
    for module in graph:
        _layer(module)


def test_no_import_goes_up_a_layer(graph: dict[str, set[str]]) -> None:
    upward = sorted(f"{source} -> {target}" for source, targets in graph.items() for target in targets if _layer(target) < _layer(source))
    assert not upward, "imports from a lower layer to a higher one:\n" + "\n".join(upward)


def test_no_import_circle(graph: dict[str, set[str]]) -> None:
    # Tarjan's strongly connected components: any component of more than one module is a circle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)
