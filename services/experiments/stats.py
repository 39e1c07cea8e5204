"""Statistics for comparing heads over training seeds: sample spread, Welch's t-test, Holm's correction
and bootstrap confidence intervals over seeds.

Each seed's figure (its 150-episode evaluation mean) is one observation: episodes of one seed share one
trained network, so they are not independent draws of the head's performance.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; nan for one value, both nan for none)."""
    if not values:
        return math.nan, math.nan
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def fmt(values: list[float], digits: int = 1) -> str:
    """mean ± sample std (ddof 1) over seeds; the mean alone for one seed; – for none."""
    m, s = mean_std(values)
    if math.isnan(m):
        return "–"
    return f"{m:.{digits}f}" if math.isnan(s) else f"{m:.{digits}f} ± {s:.{digits}f}"


@dataclass(frozen=True)
class Welch:
    """Welch's unequal-variance t-test of mean(a) - mean(b), two-sided."""

    diff: float
    t: float
    df: float
    p: float
    n_a: int
    n_b: int

    def text(self) -> str:
        if math.isnan(self.p):
            return f"{self.diff:+.1f} (no test: n {self.n_a} and {self.n_b}, or no spread)"
        return f"{self.diff:+.1f} (t {self.t:.2f}, df {self.df:.1f}, p {format_p(self.p)})"


def welch(a: list[float], b: list[float]) -> Welch:
    """Welch's t-test; p is nan where it is undefined (fewer than 2 values a side, or no spread at all)."""
    diff = float(np.mean(a) - np.mean(b)) if a and b else math.nan
    if len(a) < 2 or len(b) < 2 or (np.var(a) == 0 and np.var(b) == 0):
        return Welch(diff, math.nan, math.nan, math.nan, len(a), len(b))
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    with warnings.catch_warnings():  # nearly equal values: scipy warns of precision, the p is still right
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.ttest_ind(a, b, equal_var=False)
    return Welch(diff, float(result.statistic), float(df), float(result.pvalue), len(a), len(b))


def holm(pvalues: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the given order (nan stays nan and is not counted)."""
    known = sorted((p, i) for i, p in enumerate(pvalues) if not math.isnan(p))
    adjusted = [math.nan] * len(pvalues)
    running = 0.0
    for rank, (p, i) in enumerate(known):
        running = max(running, min(1.0, (len(known) - rank) * p))
        adjusted[i] = running
    return adjusted


def format_p(p: float) -> str:
    if math.isnan(p):
        return "–"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def significant_gaps(verb: str, comparisons: tuple[tuple[str, list[str]], ...]) -> str:
    """``verb`` followed by each non-empty comparison (``"significantly higher than gru"``), joined.

    Empty groups are left out rather than named "no head"; with none left, the sentence says so.
    """
    parts = [f"significantly {word} than {', '.join(names)}" for word, names in comparisons if names]
    return f"{verb} " + " and ".join(parts) if parts else "showed no significant gap to any other head"


BOOTSTRAP_RESAMPLES = 10_000


def bootstrap_ci(
    a: list[float], b: list[float] | None = None, *, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES
) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(a), or of mean(a) - mean(b), resampling each side's seeds
    with replacement (numpy's default_rng seeded 0, so a report redraws the same interval); (nan, nan)
    with fewer than 2 values a side."""
    if len(a) < 2 or (b is not None and len(b) < 2):
        return math.nan, math.nan
    rng = np.random.default_rng(0)
    means = rng.choice(np.asarray(a, float), size=(resamples, len(a))).mean(axis=1)
    if b is not None:
        means = means - rng.choice(np.asarray(b, float), size=(resamples, len(b))).mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def plateau(updates: Sequence[int], scores: Sequence[float], tolerance: float, points: int = 3) -> int | None:
    """Where a learning curve stops rising: the first update count U at which the best score so far is
    within ``tolerance`` of the best score of the whole curve, provided at least ``points`` points
    follow U (so after U the score never again rises more than ``tolerance`` above what it had reached,
    over at least ``points`` evaluations). None: no plateau within the budget (the curve was still
    rising within its last ``points`` points, or has too few points to tell).

    ``scores``: a head's clean mean score at each of ``updates`` (the mean over its seeds), in the
    order of ``updates``; points whose score is nan are left out. A curve that falls after its best
    still has its plateau at that best: the rule asks when more training stopped helping, not whether
    it hurt.
    """
    if len(updates) != len(scores):
        raise ValueError(f"{len(updates)} update counts for {len(scores)} scores")
    if tolerance < 0 or points < 1:
        raise ValueError("tolerance must be >= 0 and points >= 1")
    curve = [(u, s) for u, s in zip(updates, scores) if not math.isnan(s)]
    if any(b <= a for a, b in itertools.pairwise(updates)):
        raise ValueError("update counts must rise")
    if len(curve) <= points:
        return None
    best = max(s for _, s in curve)
    running = -math.inf
    for i, (u, s) in enumerate(curve):
        running = max(running, s)
        if running >= best - tolerance:
            return u if len(curve) - 1 - i >= points else None
    return None  # not reached: the last point is at most the best
