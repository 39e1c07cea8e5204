"""The layering rule: services meet only over Zenoh, so no service package imports another
(shared shell helpers live in services/bus.py and services/runtime.py, the rest in common/), and
common/ imports no service at all."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SERVICES = ("actor", "learner", "infer", "monitor")


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (inside functions too), relative imports resolved."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join([*parts[: len(parts) - node.level + 1], *([base] if base else [])])
            found.add(base)
            found |= {f"{base}.{alias.name}" for alias in node.names}
    return found


def test_no_service_imports_another_service() -> None:
    crossings = []
    for name in SERVICES:
        files = sorted((ROOT / "services" / name).rglob("*.py"))
        assert files, f"services/{name} has no Python files"
        for path in files:
            for module in imported_modules(path):
                for other in SERVICES:
                    if other != name and (
                        module == f"services.{other}" or module.startswith(f"services.{other}.")
                    ):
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


def test_the_check_sees_an_import_hidden_in_a_function(tmp_path: Path) -> None:
    probe = ROOT / "services" / "infer" / "service.py"
    assert "services.runtime" in imported_modules(probe)
    fake = ROOT / "services" / "actor" / "_layers_probe.py"
    try:
        fake.write_text("def f() -> None:\n    from ..learner import service\n")
        assert "services.learner.service" in imported_modules(fake)
    finally:
        fake.unlink()
