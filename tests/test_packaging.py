"""The package as a user gets it: ``python -m build`` makes an sdist and, from that sdist, a wheel; the
wheel installs into fresh virtual environments, the thin actor's (``[actor]``: neither torch nor ncps)
and the trainer's (``[train]``), and the ``ncpdoom`` command runs in each, outside the source tree.

The wheel's top-level packages are ``common`` and ``services``, generic names in site-packages: the test
below holds the wheel to those two and its dist-info, so nothing else lands there unnoticed.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tarfile
import time
import tomllib
import venv
import zipfile
from dataclasses import dataclass
from email.parser import Parser
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
VERSION: str = PROJECT["version"]
# The CPU build of PyTorch, as `make setup` installs it (a bare `torch` would pull a CUDA build of GBs).
TORCH_SPEC = re.search(r"^TORCH_SPEC \?= (\S+)$", (REPO / "Makefile").read_text(), re.MULTILINE)


@dataclass(frozen=True)
class Dist:
    wheel: Path
    sdist: Path


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Dist:
    """``python -m build`` of this tree: the sdist, then the wheel built from the unpacked sdist."""
    out = tmp_path_factory.mktemp("dist")
    start = time.monotonic()
    built = subprocess.run(
        [sys.executable, "-m", "build", "--outdir", str(out), str(REPO)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-3000:]
    print(f"python -m build: {time.monotonic() - start:.1f} s")
    wheels, sdists = sorted(out.glob("*.whl")), sorted(out.glob("*.tar.gz"))
    assert [w.name for w in wheels] == [f"ncpdoom-{VERSION}-py3-none-any.whl"]
    assert [s.name for s in sdists] == [f"ncpdoom-{VERSION}.tar.gz"]
    return Dist(wheels[0], sdists[0])


def _tree_files(package: str, pattern: str) -> set[str]:
    return {
        p.relative_to(REPO).as_posix()
        for p in (REPO / package).rglob(pattern)
        if "__pycache__" not in p.parts and p.is_file()
    }


def test_the_wheel_holds_the_two_packages_their_types_data_and_metadata(dist: Dist) -> None:
    with zipfile.ZipFile(dist.wheel) as whl:
        names = set(whl.namelist())
        info = f"ncpdoom-{VERSION}.dist-info"
        metadata = Parser().parsestr(whl.read(f"{info}/METADATA").decode())
        top_level = whl.read(f"{info}/top_level.txt").decode().split()
        entry_points = whl.read(f"{info}/entry_points.txt").decode()
    assert {n.split("/", 1)[0] for n in names} == {"common", "services", info}
    assert sorted(top_level) == ["common", "services"]
    source = _tree_files("common", "*.py") | _tree_files("services", "*.py")
    assert {n for n in names if n.endswith(".py")} == source
    assert {"common/py.typed", "services/py.typed"} <= names
    static = _tree_files("services/monitor/static", "*")
    assert static and static <= names, "the dashboard's files must ship in the wheel"
    assert f"{info}/licenses/LICENSE" in names
    assert "ncpdoom = services.cli:main" in entry_points
    assert metadata["Version"] == VERSION and metadata["License-Expression"] == "MIT"
    assert "Typing :: Typed" in metadata.get_all("Classifier", [])
    assert metadata.get_all("Project-URL"), "no [project.urls]"
    assert set(metadata.get_all("Provides-Extra", [])) >= {"actor", "train"}


def test_the_sdist_holds_what_builds_the_wheel_and_the_changelog(dist: Dist) -> None:
    with tarfile.open(dist.sdist) as sdist:
        names = {m.name.split("/", 1)[1] for m in sdist.getmembers() if "/" in m.name}
    assert {"pyproject.toml", "README.md", "LICENSE", "CHANGELOG.md", "common/py.typed"} <= names
    assert "services/monitor/static/index.html" in names
    assert not any(n.startswith("tests/") for n in names), "half of the suite does not run outside the repo"


def test_the_readme_installs_the_wheel_that_is_built(dist: Dist) -> None:
    """The README installs a file from dist/ (ncpdoom is on no index), named as the build names it."""
    readme = (REPO / "README.md").read_text()
    named = set(re.findall(r"dist/(ncpdoom-[\w.+-]+\.whl)", readme))
    assert named == {dist.wheel.name}, named
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        index = re.search(r"pip install ['\"]?ncpdoom\[", doc.read_text())
        assert index is None, f"{doc.name} installs ncpdoom from an index that has none"


def test_the_changelog_carries_the_version() -> None:
    """Keep a Changelog headings; the newest release is the version pyproject.toml gives."""
    headings = re.findall(r"^## (.+)$", (REPO / "CHANGELOG.md").read_text(), re.MULTILINE)
    release = re.compile(r"\[(\d+\.\d+\.\d+)\] - \d{4}-\d{2}-\d{2}")
    assert headings and all(h == "[Unreleased]" or release.fullmatch(h) for h in headings), headings
    releases = [m.group(1) for h in headings if (m := release.fullmatch(h))]
    assert releases and releases[0] == VERSION, (
        f"CHANGELOG.md's newest release {releases[:1]}, pyproject {VERSION}"
    )


def _fresh_env(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return env_dir / "bin", env


def _install(bindir: Path, env: dict[str, str], *requirements: str) -> None:
    start = time.monotonic()
    install = subprocess.run(
        [
            str(bindir / "python"),
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            *requirements,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=840,
    )
    assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-3000:]
    print(f"pip install {' '.join(Path(r).name for r in requirements)}: {time.monotonic() - start:.1f} s")


def _run(bindir: Path, env: dict[str, str], cwd: Path, *argv: str) -> str:
    """A command of the fresh environment, from a folder outside the source tree."""
    exe = str(bindir / argv[0]) if (bindir / argv[0]).exists() else argv[0]
    out = subprocess.run([exe, *argv[1:]], capture_output=True, text=True, env=env, cwd=cwd, timeout=300)
    assert out.returncode == 0, f"{argv}: {out.stdout[-1000:]}{out.stderr[-2000:]}"
    return out.stdout


def _check_command(bindir: Path, env: dict[str, str], cwd: Path) -> None:
    assert _run(bindir, env, cwd, "ncpdoom", "--version").strip() == f"ncpdoom {VERSION}"
    assert "--inference" in _run(bindir, env, cwd, "ncpdoom", "actor", "--help")
    where = _run(
        bindir, env, cwd, "python", "-c", "import common, services; print(common.__file__, services.__file__)"
    )
    assert all(Path(p).is_relative_to(bindir.parent) for p in where.split()), where


@pytest.mark.timeout(900)
def test_the_thin_wheel_runs_the_actor_without_torch(dist: Dist, tmp_path: Path) -> None:
    bindir, env = _fresh_env(tmp_path)
    _install(bindir, env, f"{dist.wheel}[actor]")
    for module in ("torch", "ncps"):
        probe = subprocess.run(
            [str(bindir / "python"), "-c", f"import {module}"], capture_output=True, cwd=tmp_path
        )
        assert probe.returncode != 0, f"{module} came with ncpdoom[actor]"
    _check_command(bindir, env, tmp_path)
    _run(bindir, env, tmp_path, "python", "-c", "import vizdoom, zenoh, cv2")


@pytest.mark.timeout(900)
def test_the_train_wheel_builds_every_model(dist: Dist, tmp_path: Path) -> None:
    assert TORCH_SPEC is not None, "the Makefile's TORCH_SPEC line moved"
    bindir, env = _fresh_env(tmp_path)
    _install(bindir, env, f"{dist.wheel}[train]", TORCH_SPEC.group(1))
    _check_command(bindir, env, tmp_path)
    table = _run(bindir, env, tmp_path, "ncpdoom", "models")
    assert re.search(r"^ncp\s+LTC, NCP 12 inter/8 command/3 motor", table, re.MULTILINE), table
