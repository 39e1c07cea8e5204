"""The thin install's promise (``ncpdoom[actor]``: no torch, no ncps), checked by imports.

Torch lives in ``common/agent/`` and ``common/learning/``. Everything else under ``common/`` imports
neither torch nor ncps nor those two packages' modules, anywhere in the file: at the top, inside a
function, under ``TYPE_CHECKING``. The exceptions are the few torch-free modules of agent/ and learning/
that the thin actor runs (:data:`THIN`); they import nothing torch when they are imported. The two
packages' ``__init__`` files import nothing but :mod:`common.moved`, so that importing a thin module does
not pull in its torch siblings. Then all of it, with the thin actor's own modules, is imported in an
interpreter where torch and ncps cannot be imported.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]
COMMON = REPO / "common"

TORCH = frozenset({"torch", "ncps"})
TORCH_PACKAGES = ("common.agent", "common.learning")
# The torch-free modules of the torch packages that the thin actor imports: the pace gate (the actor
# service) and the weights gate (services/runtime.py).
THIN = ("common.learning.pacing", "common.agent.weights_gate")
# What `ncpdoom actor --inference remote` imports: the CLI, the actor service and its remote loop.
THIN_ACTOR = ("services.cli", "services.actor.service", "services.actor.remote")
IMPORT_FUNCTIONS = frozenset({"import_module", "__import__"})


class Import(NamedTuple):
    line: int
    name: str  # a module, or ``module.attribute`` for ``from module import attribute``
    at_import: bool  # runs when the module is imported: not inside a function, not under TYPE_CHECKING


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _absolute(module: str | None, level: int, importer: str, is_package: bool) -> str:
    if not level:
        return module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


def imports(source: str, importer: str, is_package: bool = False) -> Iterator[Import]:
    """Every import in ``source`` (the module ``importer``): statements anywhere in the file and
    ``importlib.import_module``/``__import__`` calls with a literal name."""

    def visit(node: ast.AST, at_import: bool) -> Iterator[Import]:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(node.lineno, alias.name, at_import)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node.module, node.level, importer, is_package)
            yield Import(node.lineno, base, at_import)
            for alias in node.names:
                if alias.name != "*":
                    yield Import(node.lineno, f"{base}.{alias.name}", at_import)
        elif isinstance(node, ast.Call):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            first = node.args[0] if node.args else None
            if (
                called in IMPORT_FUNCTIONS
                and isinstance(first, ast.Constant)
                and isinstance(first.value, str)
            ):
                yield Import(node.lineno, first.value, at_import)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            at_import = False
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from visit(node.test, at_import)
            for statement in node.body:
                yield from visit(statement, False)
            for statement in node.orelse:
                yield from visit(statement, at_import)
            return
        for child in ast.iter_child_nodes(node):
            yield from visit(child, at_import)

    yield from visit(ast.parse(source), True)


def is_torch(name: str) -> bool:
    """Whether importing ``name`` means torch: torch or ncps themselves, or a module of the torch
    packages that is not one of :data:`THIN` (nor inside one)."""
    if name.split(".")[0] in TORCH:
        return True
    in_torch_package = any(name.startswith(f"{package}.") for package in TORCH_PACKAGES)
    return in_torch_package and not any(name == t or name.startswith(f"{t}.") for t in THIN)


def _path(module: str) -> Path:
    path = REPO / Path(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def torch_free_files() -> list[Path]:
    """Every module file under common/ but the torch packages' modules (their ``__init__`` included)."""
    inits = [_path(package) for package in TORCH_PACKAGES]
    return sorted(
        p for p in COMMON.rglob("*.py") if p in inits or not any(i.parent in p.parents for i in inits)
    )


def violations(path: Path, at_import_only: bool) -> list[str]:
    """``FILE:LINE imports NAME`` for each line of ``path`` that imports torch (its first such name)."""
    name = module_name(path)
    found = imports(path.read_text(), name, is_package=path.name == "__init__.py")
    first: dict[int, str] = {}
    for i in found:
        if is_torch(i.name) and (i.at_import or not at_import_only):
            first.setdefault(i.line, i.name)
    return [f"{path.relative_to(REPO)}:{line} imports {what}" for line, what in sorted(first.items())]


def test_the_checker_finds_every_kind_of_torch_import() -> None:
    source = """
import os
import torch.nn as nn
from typing import TYPE_CHECKING
if TYPE_CHECKING:
    from ncps.torch import LTC
else:
    from common.learning import drqn
def f():
    from common.agent.models import build_model
    import importlib
    return importlib.import_module("torch")
from common.agent.weights_gate import WeightsGate
from common.learning.pacing import PaceGate
from common.wire import codec
from .. import learning
from ..learning import replay
"""
    found = [(i.line, i.name, i.at_import) for i in imports(source, "common.env.x") if is_torch(i.name)]
    assert found == [
        (3, "torch.nn", True),
        (6, "ncps.torch", False),
        (6, "ncps.torch.LTC", False),
        (8, "common.learning.drqn", True),
        (10, "common.agent.models", False),
        (10, "common.agent.models.build_model", False),
        (12, "torch", False),
        (17, "common.learning.replay", True),
    ]


def test_nothing_outside_agent_and_learning_imports_torch() -> None:
    files = torch_free_files()
    names = {module_name(p) for p in files}
    assert {"common.config", "common.env.doom"} <= names
    assert {"common.agent", "common.learning"} <= names  # the packages' __init__ files
    assert not names & {"common.agent.models", "common.learning.drqn"}
    problems = [v for path in files for v in violations(path, at_import_only=False)]
    assert not problems, "torch outside common/agent and common/learning:\n" + "\n".join(problems)


def test_the_torch_packages_init_files_import_nothing_but_the_old_names_table() -> None:
    for package in TORCH_PACKAGES:
        path = _path(package)
        found = [i for i in imports(path.read_text(), package, is_package=True) if i.name]
        others = [i for i in found if i.name not in ("common", "common.moved")]
        assert not others, f"{path.relative_to(REPO)} imports {[(i.line, i.name) for i in others]}"


def test_the_thin_modules_of_the_torch_packages_import_no_torch_when_imported() -> None:
    problems = [v for module in THIN for v in violations(_path(module), at_import_only=True)]
    assert not problems, "a thin module imports torch when imported:\n" + "\n".join(problems)


PROBE = """
import importlib, json, sys
sys.modules["torch"] = None  # `import torch` (and torch.anything) raises ImportError
sys.modules["ncps"] = None
failed = {}
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed[name] = f"{type(exc).__name__}: {exc}"
print(json.dumps(failed))
"""


def test_the_thin_actor_and_every_torch_free_module_import_without_torch() -> None:
    modules = [*sorted(module_name(p) for p in torch_free_files()), *THIN, *THIN_ACTOR]
    control = "common.agent.models"  # torch's own: it must fail there, or torch was not kept out
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *modules, control],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    failed = json.loads(out.stdout.strip().splitlines()[-1])
    assert "torch" in failed.pop(control, ""), f"{control} imported without torch"
    assert not failed, "needs torch or ncps:\n" + "\n".join(f"{k}: {v}" for k, v in failed.items())
