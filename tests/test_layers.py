"""The package's import graph against its declared layer order: no cycle, no upward import, no import of the root.

Every ``import`` and ``from ... import`` of a ``findernet`` module counts, at any depth (inside functions and
``if TYPE_CHECKING:`` blocks too): a lazy import still ties the two modules together.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SOURCE = Path(__file__).resolve().parents[1] / "src"
ROOT = "findernet"

# The layers, lowest first: a module may import only from its own layer or a lower one. A module belongs to
# the layer of the longest prefix naming it (``findernet.multirobot.wire`` is detection, the rest of
# ``findernet.multirobot`` systems); the root entry ``findernet`` names the root package (__init__.py) only.
LAYERS = (
    (
        "foundation",
        ("findernet.errors", "findernet.geometry", "findernet.runtime", "findernet.quantization", "findernet.lru"),
    ),
    ("data", ("findernet.config", "findernet.io")),
    ("frontend", ("findernet.canonical", "findernet.submap", "findernet.dem")),
    ("simulation", ("findernet.sim",)),
    ("model", ("findernet.models",)),
    ("matching", ("findernet.closure", "findernet.database")),
    (
        "detection",
        (
            "findernet.detect",
            "findernet.odometry",
            "findernet.retrieval",
            "findernet.multirobot.wire",
            "findernet.multirobot.signing",
        ),
    ),
    ("systems", ("findernet.slam", "findernet.loop_closer", "findernet.multirobot")),
    (
        "evaluation",
        ("findernet.eval", "findernet.experiments", "findernet.train", "findernet.distributed", "findernet.viewer"),
    ),
    ("apps", ("findernet.apps",)),
    ("cli", ("findernet.cli",)),
    ("front", (ROOT,)),
)


def layer_of(module: str) -> tuple[int, str] | None:
    """(number from 1, name) of the module's layer; None for a module the table does not place."""
    best = None
    for number, (name, prefixes) in enumerate(LAYERS, start=1):
        for prefix in prefixes:
            matches = module == prefix or (prefix != ROOT and module.startswith(prefix + "."))
            if matches and (best is None or len(prefix) > best[0]):
                best = (len(prefix), number, name)
    return None if best is None else best[1:]


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its own name, for its __init__.py)."""
    modules = {}
    for path in sorted((SOURCE / ROOT).rglob("*.py")):
        parts = path.relative_to(SOURCE).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


MODULES = _modules()


def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported findernet module, line, names the root package itself) for every import in the module."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [
                (alias.name, node.lineno, alias.name == ROOT)
                for alias in node.names
                if alias.name.split(".")[0] == ROOT
            ]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != ROOT:
                continue
            for alias in node.names:
                target = f"{base}.{alias.name}"
                found.append((target if target in MODULES else base, node.lineno, base == ROOT))
    return sorted(set(found), key=lambda edge: (edge[1], edge[0]))


EDGES = {module: _imports(module, path) for module, path in MODULES.items()}


def _where(module: str, line: int) -> str:
    return f"{MODULES[module].relative_to(SOURCE.parent)}:{line}"


def test_every_module_has_a_layer():
    unplaced = [module for module in MODULES if layer_of(module) is None]
    assert not unplaced, "modules missing from LAYERS in tests/test_layers.py: " + ", ".join(unplaced)


def test_no_import_cycle():
    graph = {
        module: sorted({target for target, _, _ in edges if target in MODULES and target != module})
        for module, edges in EDGES.items()
    }
    cycles = [" -> ".join([*component, component[0]]) for component in _cycles(graph)]
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def _cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """One cycle through each strongly connected component of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while not component or component[-1] != node:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                components.append(set(component))

    for node in graph:
        if node not in index:
            visit(node)
    return [_cycle_in(graph, component) for component in components]


def _cycle_in(graph: dict[str, list[str]], component: set[str]) -> list[str]:
    """A shortest cycle through the component's first module (by name), found breadth first."""
    start = min(component)
    paths = {start: [start]}
    queue = [start]
    for node in queue:
        for target in graph[node]:
            if target == start:
                return paths[node]
            if target in component and target not in paths:
                paths[target] = [*paths[node], target]
                queue.append(target)
    raise AssertionError(f"no cycle through {start}")  # a strongly connected component always has one


def test_no_import_from_a_higher_layer():
    upward = []
    for module, edges in EDGES.items():
        own = layer_of(module)
        for target, line, _ in edges:
            theirs = layer_of(target)
            if own is not None and theirs is not None and theirs[0] > own[0]:
                upward.append(
                    f"{_where(module, line)}: {module} (layer {own[0]} {own[1]}) imports {target} "
                    f"(layer {theirs[0]} {theirs[1]})"
                )
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_module_imports_the_root_package():
    found = [
        f"{_where(module, line)}: {module} imports the root package {ROOT!r}"
        for module, edges in EDGES.items()
        if module != ROOT
        for _, line, root in edges
        if root
    ]
    assert not found, "use findernet.runtime (or the module itself), not the root package:\n" + "\n".join(found)


@pytest.mark.parametrize(
    ("module", "layer"),
    [
        ("findernet", "front"),
        ("findernet.multirobot.wire", "detection"),
        ("findernet.multirobot.agent", "systems"),
        ("findernet.io.registry", "data"),
        ("findernet.iox", None),
        ("findernet.cli.options", "cli"),
    ],
)
def test_the_longest_prefix_places_a_module(module, layer):
    assert (layer_of(module) or (None, None))[1] == layer
