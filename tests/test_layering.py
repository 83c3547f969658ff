"""The package's import layering, read from the source with :mod:`ast`.

Every ``import`` statement counts, at module level or inside a function, under
``if TYPE_CHECKING:`` or in a ``try``: ``import a.b``, ``from a import b`` (``b`` resolved
to the submodule ``a.b`` when it is one) and relative imports. The graph's nodes are the
modules under ``defgoal_sys/`` (a package is its ``__init__``); an edge ``a -> b`` means
``a`` names ``b`` in an import. The checks:

* the graph has no cycle;
* only ``defgoal_sys.services`` (and its submodules) imports ``zenoh`` or
  ``defgoal_sys.services``: the core never depends on the transport;
* ``defgoal_sys.tasks.*`` (scene rules: params, layout, waypoints, success) imports
  nothing of the diagram, the episode runner, the data pipeline, the networks or the
  services.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "defgoal_sys"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE

TRANSPORT = ("zenoh", f"{PACKAGE}.services")
TASK_FORBIDDEN = tuple(
    f"{PACKAGE}.{name}" for name in ("station", "diagram", "episode", "data", "nets", "services")
)


def _module_name(path: Path, package_dir: Path) -> str:
    """``defgoal_sys/a/b.py`` -> ``defgoal_sys.a.b``; ``defgoal_sys/a/__init__.py`` -> ``defgoal_sys.a``."""
    parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _package_modules(package_dir: Path) -> dict[str, Path]:
    """Every module of the package in ``package_dir``, by dotted name."""
    return {
        _module_name(path, package_dir): path for path in sorted(package_dir.rglob("*.py"))
    }


def _is_within(name: str, prefix: str) -> bool:
    """Whether dotted ``name`` is ``prefix`` or one of its submodules."""
    return name == prefix or name.startswith(prefix + ".")


def _imported_names(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The absolute dotted names that ``module`` imports, anywhere in its source.

    ``from a import b`` yields ``a.b`` when that is a module of the package, else ``a``.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # A package's __init__ is its own anchor; a module's anchor is its package.
                anchor = module.split(".")
                drop = node.level - 1 if is_package else node.level
                anchor = anchor[: len(anchor) - drop] if drop else anchor
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                names.add(candidate if candidate in modules else base)
    return names


def _import_graph(
    package_dir: Path = PACKAGE_DIR,
) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(intra-package edges, every imported name) per module of the package."""
    modules = _package_modules(package_dir)
    imported = {name: _imported_names(name, path, modules) for name, path in modules.items()}
    edges = {}
    for name, targets in imported.items():
        internal = set()
        for target in targets:
            # Longest prefix that is a module of the package: ``a.b.func`` -> ``a.b``.
            parts = target.split(".")
            while parts and ".".join(parts) not in modules:
                parts.pop()
            if parts and ".".join(parts) != name:
                internal.add(".".join(parts))
        edges[name] = internal
    return edges, imported


def _cyclic_groups(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative).

    Each is a set of modules that all reach each other through imports; sorted lists.
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(sorted(component))
    return sorted(components)


def _cycle_through(edges: dict[str, set[str]], component: list[str]) -> list[str]:
    """A shortest import cycle ``[a, ..., a]`` from the first module of ``component``."""
    members = set(component)
    start = component[0]
    previous = {start: None}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(edges[node] & members):
                if child == start:
                    cycle = [start]
                    while node is not None:
                        cycle.append(node)
                        node = previous[node]
                    return cycle[::-1]
                if child not in previous:
                    previous[child] = node
                    following.append(child)
        frontier = following
    raise AssertionError(f"{component}: not strongly connected")


def _find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One import cycle per cyclic group of the graph (empty when there is none)."""
    return [_cycle_through(edges, component) for component in _cyclic_groups(edges)]


EDGES, IMPORTED = _import_graph()


def test_graph_is_read():
    """The parser sees the package and the edges that are known to exist."""
    assert f"{PACKAGE}.scenario" in EDGES
    assert f"{PACKAGE}.scene.builder" in EDGES
    assert any(f"{PACKAGE}.scenario" in targets for targets in EDGES.values())


def test_relative_and_from_package_imports_resolve(tmp_path):
    """``from . import sub``, ``from .sub import f`` and ``from pkg import sub`` name ``pkg.sub``."""
    package = tmp_path / PACKAGE
    (package / "inner").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "inner" / "__init__.py").write_text("from . import leaf\n")
    (package / "inner" / "leaf.py").write_text("from .. import top\nfrom ..top import f\n")
    (package / "inner" / "other.py").write_text(
        "def g():\n    from defgoal_sys.inner import leaf, NAME\n"
    )
    (package / "top.py").write_text("import defgoal_sys.inner.leaf as leaf\n")
    edges, _ = _import_graph(package)
    assert edges[f"{PACKAGE}.inner"] == {f"{PACKAGE}.inner.leaf"}
    assert edges[f"{PACKAGE}.inner.leaf"] == {f"{PACKAGE}.top"}
    assert edges[f"{PACKAGE}.inner.other"] == {f"{PACKAGE}.inner.leaf", f"{PACKAGE}.inner"}
    assert _find_cycles(edges) == [
        [f"{PACKAGE}.inner.leaf", f"{PACKAGE}.top", f"{PACKAGE}.inner.leaf"]
    ]


def test_no_import_cycles():
    """No chain of imports, counting function-local ones, leads back to where it started."""
    groups = _cyclic_groups(EDGES)
    report = [
        f"{len(component)} modules import each other: {', '.join(component)}\n"
        f"  e.g. {' -> '.join(cycle)}"
        for component, cycle in zip(groups, _find_cycles(EDGES))
    ]
    assert not report, "import cycles:\n" + "\n".join(report)


@pytest.mark.parametrize("forbidden", TRANSPORT)
def test_only_services_import_the_transport(forbidden):
    """Zenoh and the services package are imported from inside defgoal_sys.services only."""
    offenders = sorted(
        f"{module} imports {name}"
        for module, names in IMPORTED.items()
        if not _is_within(module, f"{PACKAGE}.services")
        for name in names
        if _is_within(name, forbidden)
    )
    assert not offenders, "\n".join(offenders)


def test_tasks_are_pure_scene_rules():
    """Task modules import no diagram, episode, data, nets or services module."""
    offenders = sorted(
        f"{module} imports {name}"
        for module, names in IMPORTED.items()
        if _is_within(module, f"{PACKAGE}.tasks")
        for name in names
        for forbidden in TASK_FORBIDDEN
        if _is_within(name, forbidden)
    )
    assert not offenders, "\n".join(offenders)
