"""``make test`` installs no system package: where no container engine is installed, the container test
(tests/system/test_containers.py) skips in one line that says so, in seconds, and installs nothing. The
engine is installed only by the commands that ask for it, ``make compose-test`` and .ci/run."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_without_an_engine_the_container_test_skips_in_one_line(tmp_path: Path) -> None:
    # A PATH with the shell engine.sh runs in and this environment's Python, but no podman and no apt-get.
    tools = tmp_path / "bin"
    tools.mkdir()
    for name in ("bash", "dirname"):
        found = shutil.which(name)
        assert found is not None, name
        (tools / name).symlink_to(found)
    env = {**os.environ, "PATH": f"{tools}{os.pathsep}{Path(sys.executable).parent}"}
    start = time.monotonic()
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-ra",
            "-p",
            "no:cacheprovider",
            "tests/system/test_containers.py",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    took = time.monotonic() - start
    # The file skips whole at collection, so pytest run on it alone collects nothing (exit 5).
    assert run.returncode == pytest.ExitCode.NO_TESTS_COLLECTED, run.stdout[-3000:] + run.stderr[-2000:]
    skipped = [line for line in run.stdout.splitlines() if line.startswith("SKIPPED")]
    assert len(skipped) == 1, run.stdout[-3000:]
    assert "engine: not installed" in skipped[0], skipped[0]
    assert re.search(r"^1 skipped in ", run.stdout, re.MULTILINE), run.stdout[-1000:]
    assert took < 120, f"the skip took {took:.0f} s"
    print(f"the container test skipped in {took:.1f} s: {skipped[0]}")


def test_make_test_runs_no_installer() -> None:
    """What ``make test`` would run (``make -n``), without a line that installs system packages."""
    dry = subprocess.run(["make", "-n", "test"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert dry.returncode == 0, dry.stderr
    assert "pytest" in dry.stdout
    for installer in ("engine.sh install", "apt-get", "images.sh"):
        assert installer not in dry.stdout, f"make test runs {installer}"
    compose = subprocess.run(["make", "-n", "compose-test"], cwd=REPO, capture_output=True, text=True)
    assert "engine.sh install" in compose.stdout, "make compose-test installs the engine it needs"
