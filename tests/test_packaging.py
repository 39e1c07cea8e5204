"""The package extras as a user installs them: ``pip install 'ncpdoom[actor]'`` into a fresh venv gives
a thin actor with neither torch nor ncps, whose command still works."""

from __future__ import annotations

import subprocess
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(900)
def test_the_actor_extra_installs_a_thin_actor_without_torch(tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    install = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", f"{REPO}[actor]"],
        capture_output=True,
        text=True,
        timeout=840,
    )
    assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-3000:]
    for module in ("torch", "ncps"):
        probe = subprocess.run([str(py), "-c", f"import {module}"], capture_output=True, text=True)
        assert probe.returncode != 0, f"{module} came with ncpdoom[actor]"
    out = subprocess.run(
        [str(env_dir / "bin" / "ncpdoom"), "actor", "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and "--inference" in out.stdout, out.stderr[-2000:]
    versions = subprocess.run(
        [str(py), "-c", "import vizdoom, zenoh; print('ok')"], capture_output=True, text=True
    )
    assert versions.stdout.strip() == "ok", versions.stderr[-2000:]
