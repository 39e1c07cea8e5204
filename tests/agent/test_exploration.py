"""Boltzmann sampling frequencies, greedy choice, the temperature schedule and per-actor temperatures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.agent.exploration import (
    TemperatureSchedule,
    actor_temperatures,
    boltzmann,
    boltzmann_probs,
    greedy,
)
from common.config import ExploreConfig


def test_boltzmann_probs_by_hand() -> None:
    q = np.array([0.0, math.log(2), math.log(3)])
    np.testing.assert_allclose(boltzmann_probs(q, 1.0), [1 / 6, 2 / 6, 3 / 6])
    # Halving the temperature squares the odds: 1 : 4 : 9.
    np.testing.assert_allclose(boltzmann_probs(q, 0.5), [1 / 14, 4 / 14, 9 / 14])
    # Shifting all Q-values changes nothing, and huge values do not overflow.
    np.testing.assert_allclose(boltzmann_probs(q + 1e4, 1.0), [1 / 6, 2 / 6, 3 / 6])


def test_boltzmann_frequencies_at_a_temperature() -> None:
    rng = np.random.default_rng(0)
    q = np.tile([0.0, math.log(2), math.log(3)], (60_000, 1)) * 0.3  # at temperature 0.3: 1 : 2 : 3
    actions = boltzmann(q, 0.3, rng)
    assert actions.shape == (60_000,) and actions.dtype == np.int64
    freq = np.bincount(actions, minlength=3) / len(actions)
    np.testing.assert_allclose(freq, [1 / 6, 2 / 6, 3 / 6], atol=0.01)


def test_temperature_per_row() -> None:
    rng = np.random.default_rng(1)
    q = torch.tensor([[0.0, 1.0, 0.5], [0.0, 1.0, 0.5]]).repeat(5000, 1)
    tau = np.tile([1e-3, 1e3], 5000)
    a = boltzmann(q, tau, rng)
    cold, hot = a[0::2], a[1::2]
    assert (cold == 1).all()  # nearly greedy
    np.testing.assert_allclose(np.bincount(hot, minlength=3) / len(hot), [1 / 3] * 3, atol=0.02)


def test_boltzmann_is_reproducible_and_rejects_bad_input() -> None:
    q = np.zeros((100, 3))
    a1 = boltzmann(q, 1.0, np.random.default_rng(5))
    a2 = boltzmann(q, 1.0, np.random.default_rng(5))
    np.testing.assert_array_equal(a1, a2)
    with pytest.raises(ValueError, match="temperature"):
        boltzmann(q, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="NaN"):
        boltzmann(np.array([[0.0, np.nan, 1.0]]), 1.0, np.random.default_rng(0))


def test_greedy() -> None:
    q = np.array([[0.1, 0.5, 0.2], [1.0, 1.0, 0.0], [-3.0, -2.0, -1.0]])
    assert greedy(q).tolist() == [1, 0, 2]  # a tie goes to the lowest action
    assert greedy(torch.tensor(q[0])).item() == 1


def test_temperature_schedule_end_points_and_middle() -> None:
    s = TemperatureSchedule(start=1.0, end=0.01, decay_steps=100)
    assert s(0) == pytest.approx(1.0)
    assert s(50) == pytest.approx(0.1)  # log-linear: the geometric mean at half way
    assert s(100) == pytest.approx(0.01)
    assert s(10_000) == pytest.approx(0.01)
    assert s(-5) == pytest.approx(1.0)
    assert s(30) > s(31)
    with pytest.raises(ValueError, match="> 0"):
        TemperatureSchedule(1.0, 0.0, 10)
    with pytest.raises(ValueError, match="decay_steps"):
        TemperatureSchedule(1.0, 0.1, 0)


def test_actor_temperatures_spread_the_end_temperature() -> None:
    cfg = ExploreConfig(temperature_start=2.0, temperature_end=0.05, decay_steps=1000, actor_spread=1.0)
    ends = [actor_temperatures(cfg, i, 3).end for i in range(3)]
    assert ends == pytest.approx([0.05, 0.05 * math.sqrt(2), 0.1])
    assert all(actor_temperatures(cfg, i, 3)(0) == pytest.approx(2.0) for i in range(3))
    assert actor_temperatures(cfg, 0, 1).end == pytest.approx(0.05)
    assert actor_temperatures(cfg, 0, 1).decay_steps == 1000
    with pytest.raises(ValueError, match="actor_index"):
        actor_temperatures(cfg, 3, 3)
