"""Shared fixtures. Every test seeds what it uses; nothing here talks to the network."""

from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_everything() -> None:
    torch.manual_seed(0)
    np.random.seed(0)
    torch.set_num_threads(1)
