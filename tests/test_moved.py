"""Old import paths: a name once imported from a package's ``__init__`` resolves to its home with a
warning that names it; a module that is gone fails with one line that names its new home; the
gymnasium ids still register on ``import common.env``."""

from __future__ import annotations

import importlib
import importlib.util
import re
import subprocess
import sys

import pytest

from common import moved

PACKAGES = ("common.env", "common.wire", "common.learning", "common.metrics")


def _moved_names() -> list[tuple[str, str]]:
    return [(pkg, name) for pkg in PACKAGES for name in sorted(importlib.import_module(pkg).MOVED)]


@pytest.mark.parametrize(("package", "name"), _moved_names())
def test_an_old_name_resolves_to_its_home_with_a_warning(package: str, name: str) -> None:
    table = importlib.import_module(package).MOVED
    module, _, attribute = table[name].partition(":")
    with pytest.warns(DeprecationWarning, match=re.escape(f"{package}.{name} is now {module}.{attribute}")):
        got = getattr(importlib.import_module(package), name)
    assert got is getattr(importlib.import_module(module), attribute)


@pytest.mark.parametrize("old", sorted(moved.MODULES))
def test_a_gone_module_fails_in_one_line_naming_its_home(old: str) -> None:
    with pytest.raises(ModuleNotFoundError) as failure:
        importlib.import_module(old)
    new_home = moved.MODULES[old]
    assert str(failure.value) == f"{old} is now {new_home}"
    first = new_home.split()[0]
    assert importlib.util.find_spec(first) is not None, f"{old}'s new home {first} does not exist"


def test_an_unknown_name_is_still_an_attribute_error() -> None:
    import common.wire

    with pytest.raises(AttributeError, match="no_such_name"):
        _ = common.wire.no_such_name


def test_the_sequence_builder_names_its_home() -> None:
    with pytest.raises(ImportError, match=re.escape("now common.agent.acting.SequenceBuilder")):
        from common.sequences import SequenceBuilder  # noqa: F401


def test_import_common_env_registers_the_gymnasium_ids() -> None:
    """A fresh interpreter: ``import common.env`` alone, then ``gym.make`` on an old id."""
    probe = (
        "import gymnasium as gym, common.env\n"
        "e = gym.make('ncpdoom/DoomBasic-v0', seed=1)\n"
        "obs, _ = e.reset(seed=1)\n"
        "print(obs.shape)\n"
        "e.close()\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "(85, 85)"
