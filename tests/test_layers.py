"""The layering rules, read from the import statements of common/ and services/:

* no import circle anywhere (imports inside functions and ``TYPE_CHECKING`` blocks count: a circle
  broken only by a late import is still one idea split across two files);
* services meet only over Zenoh, so nothing outside a service package (actor, learner, infer, monitor)
  imports it: what two of them share lives in services/bus.py, services/runtime.py or common/;
* common/ imports no service at all;
* services/bus.py is Zenoh only: no command-line parsing (that is services/cli.py and services/flags.py).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SERVICES = ("actor", "learner", "infer", "monitor")
LAYERS = ("common", "services")


def module_name(path: Path, root: Path = ROOT) -> str:
    """``common/wire/codec.py`` -> ``common.wire.codec``; a package's ``__init__.py`` -> the package."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, root: Path) -> list[tuple[str, list[str]]]:
    """Each import statement of a file, anywhere in it (inside functions and ``TYPE_CHECKING`` blocks
    too), as (module, names): ``import a.b`` is ``("a.b", [])``, ``from .c import d`` is
    ``("<package>.c", ["d"])`` with the relative module resolved."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    found: list[tuple[str, list[str]]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join([*parts[: len(parts) - node.level + 1], *([base] if base else [])])
            found.append((base, [alias.name for alias in node.names]))
    return found


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every name a file imports: ``from a.b import c`` gives both ``a.b`` and ``a.b.c`` (``c`` may be a
    module or a name in ``a.b``)."""
    found: set[str] = set()
    for module, names in _imports(path, root):
        found |= {module, *(f"{module}.{name}" for name in names)}
    return found


def import_graph(root: Path = ROOT, layers: tuple[str, ...] = LAYERS) -> dict[str, set[str]]:
    """Module -> the modules of ``layers`` it imports: ``from a.b import c`` is an edge to ``a.b.c`` when
    that is a module, else to ``a.b``; ``import a.b.c`` to the deepest of them that is a module. The
    package ``__init__`` files run on the way are not edges (a package that re-exports its submodules
    is no circle with them)."""
    files = {module_name(p, root): p for layer in layers for p in sorted((root / layer).rglob("*.py"))}

    def deepest(dotted: str) -> str | None:
        parts = dotted.split(".")
        return next((m for i in range(len(parts), 0, -1) if (m := ".".join(parts[:i])) in files), None)

    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        edges: set[str] = set()
        for module, names in _imports(path, root):
            targets = [f"{module}.{n}" if f"{module}.{n}" in files else module for n in names]
            for target in targets or [module]:
                if (found := deepest(target)) is not None:
                    edges.add(found)
        graph[name] = edges - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle (``[a, b, ..., a]``), or None when the graph is a DAG."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)) is not None:
            return cycle
    return None


def test_no_import_circle_in_common_or_services() -> None:
    graph = import_graph()
    assert "services.bus" in graph and "common.wire.codec" in graph["services.bus"]
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


def test_the_cycle_check_sees_a_circle_through_a_late_import(tmp_path: Path) -> None:
    pkg = tmp_path / "services"
    (pkg / "actor").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "actor" / "__init__.py").write_text("")
    (pkg / "actor" / "service.py").write_text("def run() -> None:\n    from .remote import go\n")
    (pkg / "actor" / "remote.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from services.actor.service import run\n"
    )
    (pkg / "bus.py").write_text("from services import actor\n")
    graph = import_graph(tmp_path, ("services",))
    assert graph["services.actor.service"] == {"services.actor.remote"}
    assert graph["services.bus"] == {"services.actor"}  # the package itself, nothing below it
    assert find_cycle(graph) == ["services.actor.remote", "services.actor.service", "services.actor.remote"]
    (pkg / "actor" / "remote.py").write_text("import services.bus\n")
    assert find_cycle(import_graph(tmp_path, ("services",))) is None


def test_nothing_outside_a_service_imports_it() -> None:
    crossings = []
    for path in sorted((ROOT / "services").rglob("*.py")):
        owner = path.relative_to(ROOT / "services").parts[0]
        for module in imported_modules(path):
            for name in SERVICES:
                inside = module == f"services.{name}" or module.startswith(f"services.{name}.")
                if inside and owner != name:
                    crossings.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not crossings, "\n".join(crossings)


def test_common_imports_no_service() -> None:
    crossings = [
        f"{path.relative_to(ROOT)} imports {module}"
        for path in sorted((ROOT / "common").rglob("*.py"))
        for module in imported_modules(path)
        if module == "services" or module.startswith("services.")
    ]
    assert not crossings, "\n".join(crossings)


def test_the_bus_parses_no_command_line() -> None:
    imported = imported_modules(ROOT / "services" / "bus.py")
    assert not {m for m in imported if m == "argparse" or m.startswith("argparse.")}
    assert not {m for m in imported if m.startswith("services.")}, "the bus imports no other shell module"


def test_the_check_sees_an_import_hidden_in_a_function() -> None:
    probe = ROOT / "services" / "infer" / "service.py"
    assert "services.runtime" in imported_modules(probe)
    fake = ROOT / "services" / "actor" / "_layers_probe.py"
    try:
        fake.write_text("def f() -> None:\n    from ..learner import service\n")
        assert "services.learner.service" in imported_modules(fake)
    finally:
        fake.unlink()
