"""Shared fixtures. Every test seeds what it uses; nothing here talks to the network."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ending
from processes import Procs, assert_all_gone


@pytest.fixture(autouse=True)
def _seed_everything() -> None:
    torch.manual_seed(0)
    np.random.seed(0)
    torch.set_num_threads(1)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Real service processes for one test (tests/processes.py): all stopped, and checked gone, after it."""
    p = Procs(tmp_path / "logs")
    yield from ending(p, Procs.stop_all)
    assert_all_gone(p.seen, tag=p.tag)
