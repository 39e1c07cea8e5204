"""The plateau rule of the learning curves (services/experiments/stats.plateau) on hand-made curves."""

from __future__ import annotations

import math

import pytest

from services.experiments.stats import plateau

U = [100, 200, 300, 400, 500, 600, 700, 800]


def test_a_curve_that_rises_then_holds_plateaus_where_it_reached_its_level() -> None:
    assert plateau(U, [-300, -100, 20, 60, 61, 59, 62, 60], tolerance=3) == 400


def test_a_curve_still_rising_at_the_end_has_no_plateau() -> None:
    assert plateau(U, [-300, -100, 20, 40, 50, 55, 62, 70], tolerance=3) is None
    # the best within the last `points` points counts as still rising
    late = [-300, -100, 20, 60, 61, 59, 70, 69]  # a rise of 9 at 700: only one point confirms it
    assert plateau(U, late, tolerance=3, points=3) is None
    assert plateau(U, late, tolerance=3, points=1) == 700
    assert plateau(U, late, tolerance=10, points=3) == 400


def test_the_tolerance_decides_what_counts_as_a_rise() -> None:
    scores = [-300, 50, 55, 60, 60, 60, 60, 60]
    assert plateau(U, scores, tolerance=0) == 400
    assert plateau(U, scores, tolerance=6) == 300
    assert plateau(U, scores, tolerance=11) == 200


def test_a_fall_after_the_best_keeps_the_plateau_at_the_best() -> None:
    assert plateau(U, [0, 50, 70, 40, 30, 20, 10, 0], tolerance=2) == 300


def test_flat_from_the_start_and_too_short_curves() -> None:
    assert plateau(U, [5.0] * 8, tolerance=0) == 100
    assert plateau([100, 200, 300], [1, 2, 3], tolerance=10, points=3) is None  # no point left to confirm
    assert plateau([100, 200, 300, 400], [2.5, 2, 3, 3], tolerance=1, points=3) == 100
    assert plateau([100, 200, 300, 400], [1, 2, 3, 3], tolerance=1, points=3) is None


def test_nan_points_are_left_out_and_bad_input_is_refused() -> None:
    assert plateau(U, [0, 50, math.nan, 60, 60, 60, 60, 60], tolerance=1) == 400
    with pytest.raises(ValueError):
        plateau([100, 100, 200], [1, 2, 3], tolerance=1)
    with pytest.raises(ValueError):
        plateau([100, 200], [1], tolerance=1)
    with pytest.raises(ValueError):
        plateau([100, 200], [1, 2], tolerance=-1)
