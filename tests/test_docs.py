"""The performance figures of the docs are the committed JSONs' (docs/perf/report.py renders them), and
docs/reliability.md is its template and the chaos soak's JSONs' (docs/reliability/report.py)."""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "docs" / "perf"))

import report  # type: ignore[import-not-found]  # noqa: E402
from helpers import load_script  # noqa: E402


def test_performance_docs_are_rendered_from_the_committed_json() -> None:
    stale = [p.relative_to(REPO) for p, text in report.rendered().items() if p.read_text() != text]
    assert not stale, (
        f"{stale} differ from what docs/perf/*.json give: run .venv/bin/python docs/perf/report.py"
    )


def test_a_figure_cannot_be_missing() -> None:
    """A template naming a field no JSON has fails, instead of printing nothing."""
    import jinja2
    import pytest

    env = report.environment()
    with pytest.raises(jinja2.UndefinedError):
        env.from_string("{{ perf.learner.no_such_field }}").render(perf=report.load())


def test_the_reliability_doc_is_rendered_from_the_committed_soaks() -> None:
    module = load_script(REPO / "docs" / "reliability" / "report.py")
    stale = [p.relative_to(REPO) for p, text in module.rendered().items() if p.read_text() != text]
    assert not stale, (
        f"{stale} differ from docs/reliability/: run .venv/bin/python docs/reliability/report.py"
    )
    assert module.load(), "no chaos soak recorded in docs/reliability/"


# What the docs name as a file of the repository: a path ending in one of these suffixes (a `*` in it is
# a glob that must match something), and a module written dotted, ``common.wire.codec``.
_SUFFIXES = ("py", "md", "toml", "yml", "yaml", "json", "json5", "sh", "j2")
_PATH = re.compile(
    r"(?<![\w./<>{}$~*-])((?:[\w.*-]+/)*[\w*-][\w.*-]*\.(?:" + "|".join(_SUFFIXES) + r"))(?![\w/-])"
)
_MODULE = re.compile(r"(?<![\w./-])((?:common|services)(?:\.[A-Za-z_]\w*)+)(?![\w/(-])")
_URL = re.compile(r"\b\w+://\S+")
# A pytest node id after a path: ``tests/wire/test_wire.py::test_name``.
_TEST = re.compile(r"::(\w+)")
# A placeholder the reader fills in: ``services/bench/NAME.py``, ``python -m services.SERVICE``.
_PLACEHOLDER = re.compile(r"(?:^|[/.])(?!README|LICENSE)[A-Z][A-Z_]+(?=[/.]|$)")
# Named by a doc, written by the command it gives, not a file of the tree.
_OUTPUTS = frozenset({"docs/perf/gpu.json"})


def _documents() -> list[Path]:
    """README.md and the top-level docs (not docs/results/, which are dated records)."""
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


_NOT_THE_TREE = frozenset({"__pycache__", "node_modules", "build", "dist", "ncpdoom.egg-info"})


@functools.cache
def _tree_names() -> frozenset[str]:
    """The file names of the tree, without hidden folders (the virtual environment, .git) and build output
    (:data:`_NOT_THE_TREE`)."""
    names: set[str] = set()
    for _, folders, files in os.walk(REPO):
        folders[:] = [d for d in folders if not d.startswith(".") and d not in _NOT_THE_TREE]
        names.update(files)
    return frozenset(names)


def _exists(name: str, here: Path) -> bool:
    """Whether ``name`` is a file or folder of the tree, from the root or (a link) the document's folder;
    a bare file name may live anywhere in it."""
    for base in (REPO, here):
        if "*" in name and any(base.glob(name)):
            return True
        if (base / name).exists():
            return True
    return "/" not in name and name in _tree_names()


def _is_repo_path(name: str, here: Path) -> bool:
    """A path whose first part is a folder of the repository (or of the document's folder), or a bare
    module or document name. Anything else (``RUN_DIR/summary.json``, ``published_version.json``) is
    what the program writes, not a file of the tree."""
    if _PLACEHOLDER.search(name) or name in _OUTPUTS:
        return False
    if "/" not in name:
        return name.endswith((".py", ".md"))
    first = name.split("/", 1)[0]
    return (REPO / first).is_dir() or (here / first).is_dir()


def _module_resolves(name: str) -> bool:
    """``common.x.y`` is a module (a .py file or a package) of the tree, or a module and a name that
    its source defines or imports (``common.wire.codec.encode_experience``). By path, without importing."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        base = REPO.joinpath(*parts[:n])
        source = base.with_suffix(".py") if base.with_suffix(".py").is_file() else base / "__init__.py"
        if source.is_file():
            if n == len(parts):
                return True
            return n >= 2 and re.search(rf"\b{re.escape(parts[n])}\b", source.read_text()) is not None
    return False


def _stale_references() -> list[str]:
    stale = []
    for doc in _documents():
        for number, line in enumerate(doc.read_text().splitlines(), 1):
            line = _URL.sub(" ", line)
            where = f"{doc.relative_to(REPO)}:{number}"
            for match in _PATH.finditer(line):
                name = match.group(1)
                if not _is_repo_path(name, doc.parent):
                    continue
                if not _exists(name, doc.parent):
                    stale.append(f"{where}: {name}")
                elif test := _TEST.match(line, match.end()):
                    source = (REPO / name).read_text() if (REPO / name).is_file() else ""
                    if not re.search(rf"\b(?:def|class) {test.group(1)}\b", source):
                        stale.append(f"{where}: {name}::{test.group(1)}")
            for match in _MODULE.finditer(line):
                name = match.group(1)
                if _PLACEHOLDER.search(name) or name.rsplit(".", 1)[1] in _SUFFIXES:
                    continue
                if not _module_resolves(name):
                    stale.append(f"{where}: {name}")
    return stale


def test_the_docs_name_only_files_and_modules_that_exist() -> None:
    stale = _stale_references()
    assert not stale, "the docs name what is not in the tree:\n" + "\n".join(stale)


def test_a_stale_name_is_found() -> None:
    """The check itself: a moved module and a missing file are caught, a present one and a URL are not."""
    assert not _exists("common/stepwire.py", REPO) and _exists("common/wire/codec.py", REPO)
    assert not _module_resolves("common.stepwire") and _module_resolves("common.wire.codec")
    assert _module_resolves("common.wire.codec.encode_experience")
    assert not _module_resolves("common.wire.codec.no_such_name")
    assert not _exists("outbox.py", REPO) and _exists("codec.py", REPO)
    assert _is_repo_path("outbox.py", REPO) and _is_repo_path("docs/perf/report.py", REPO)
    for written in ("RUN_DIR/summary.json", "published_version.json", "services/bench/NAME.py"):
        assert not _is_repo_path(written, REPO)
    text = "see `common/keys.py`, tests/wire/test_wire.py and https://example.org/a/b.py"
    assert [m.group(1) for m in _PATH.finditer(_URL.sub(" ", text))] == [
        "common/keys.py",
        "tests/wire/test_wire.py",
    ]


MAX_PATH_FILES = 8  # one env step to one optimizer step


def _table(text: str, name: str) -> list[list[str]]:
    """The rows of the table between ``<!-- name -->`` and ``<!-- /name -->``, cells stripped."""
    body = text.split(f"<!-- {name} -->", 1)[1].split(f"<!-- /{name} -->", 1)[0]
    rows = [line.strip().strip("|").split("|") for line in body.strip().splitlines()[2:]]
    return [[cell.strip() for cell in row] for row in rows]


def _defined(path: Path) -> set[str]:
    """``name`` and ``Class.name`` for every function, class and module-level name ``path`` defines."""
    import ast

    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        if isinstance(node, ast.ClassDef):
            names.update(
                f"{node.name}.{item.name}"
                for item in node.body
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef))
            )
        if isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
    return names


def test_the_data_path_is_eight_files_that_say_what_the_code_does() -> None:
    """docs/dataflow.md's path and its "called on the way" table name files and functions that exist,
    and the path stays within eight files."""
    text = (REPO / "docs" / "dataflow.md").read_text()
    path = _table(text, "path")
    called = _table(text, "called")
    assert 0 < len(path) <= MAX_PATH_FILES, f"the data path is {len(path)} files (at most {MAX_PATH_FILES})"
    assert [row[0] for row in path] == [str(i) for i in range(1, len(path) + 1)]
    files = [row[1].strip("`") for row in path]
    assert len(set(files)) == len(files), "a file is listed twice on the path"
    missing = []
    for file_cell, where in [(row[1], row[2]) for row in path] + [(row[0], row[1]) for row in called]:
        file = REPO / file_cell.strip("`")
        if not file.is_file():
            missing.append(f"{file_cell}: no such file")
            continue
        defined = _defined(file)
        missing += [f"{file_cell}: {n}" for n in re.findall(r"`([\w.]+)`", where) if n not in defined]
    assert not missing, "docs/dataflow.md names what the code does not have: " + ", ".join(missing)
