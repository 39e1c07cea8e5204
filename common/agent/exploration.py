"""Boltzmann (softmax-on-Q) exploration, its temperature schedule and per-actor diversity.

The paper explores with a Boltzmann policy and "a temperature schedule" it does not give (its
published code uses a fixed temperature, 0.2 in training, 0.3 deployed); we anneal the temperature from
``temperature_start`` to an end value log-linearly, and give the actors of a run different end
temperatures (Ape-X's idea, applied to the temperature instead of epsilon).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from common.config import ExploreConfig

ArrayLike = np.ndarray | torch.Tensor


def _as_numpy(q: ArrayLike | float) -> npt.NDArray[np.float64]:
    if isinstance(q, torch.Tensor):
        q = q.detach().cpu().numpy()
    return np.asarray(q, dtype=np.float64)


def boltzmann_probs(q: ArrayLike, temperature: float | ArrayLike) -> npt.NDArray[np.float64]:
    """softmax(q / temperature) over the last axis; ``temperature`` is a scalar or one per row.

    q ``[..., A]``, temperature broadcastable to ``q.shape[:-1]``, every value > 0.
    """
    qn = _as_numpy(q)
    tau = _as_numpy(temperature)
    if (tau <= 0).any() or not np.isfinite(tau).all():
        raise ValueError(f"temperature must be finite and > 0, got {tau}")
    if not np.isfinite(qn).all():
        raise ValueError("q: contains NaN or infinity")
    logits = qn / tau[..., None]
    logits -= logits.max(axis=-1, keepdims=True)
    p: npt.NDArray[np.float64] = np.exp(logits)
    probs: npt.NDArray[np.float64] = p / p.sum(axis=-1, keepdims=True)
    return probs


def boltzmann(
    q: ArrayLike, temperature: float | ArrayLike, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """Sample actions ``[...]`` (int64) from softmax(q / temperature), one uniform draw per row."""
    p = boltzmann_probs(q, temperature)
    cdf = np.cumsum(p, axis=-1)
    u = rng.random(p.shape[:-1])[..., None]
    actions: npt.NDArray[np.int64] = np.minimum((u >= cdf).sum(axis=-1), p.shape[-1] - 1).astype(np.int64)
    return actions


def greedy(q: ArrayLike) -> npt.NDArray[np.int64]:
    """argmax over the last axis (int64); ties go to the lowest action."""
    actions: npt.NDArray[np.int64] = np.argmax(_as_numpy(q), axis=-1).astype(np.int64)
    return actions


@dataclass(frozen=True, slots=True)
class TemperatureSchedule:
    """Log-linear decay from ``start`` at step 0 to ``end`` at ``decay_steps``, then flat at ``end``.

    ``temperature(s) = start * (end / start) ** (min(s, decay_steps) / decay_steps)``: each step
    multiplies the temperature by the same factor, so the time spent near each order of magnitude
    is equal (a linear decay would spend almost all of it at the hot end).
    """

    start: float
    end: float
    decay_steps: int

    def __post_init__(self) -> None:
        if not (self.start > 0 and self.end > 0 and math.isfinite(self.start) and math.isfinite(self.end)):
            raise ValueError(f"temperatures must be finite and > 0, got start={self.start}, end={self.end}")
        if self.decay_steps < 1:
            raise ValueError(f"decay_steps must be >= 1, got {self.decay_steps}")

    def __call__(self, step: int) -> float:
        frac = min(max(step, 0), self.decay_steps) / self.decay_steps
        return float(self.start * (self.end / self.start) ** frac)


def actor_temperatures(cfg: ExploreConfig, actor_index: int, num_actors: int) -> TemperatureSchedule:
    """The schedule of actor ``actor_index`` of ``num_actors``.

    All actors start at ``temperature_start``; actor i ends at
    ``temperature_end * (1 + actor_spread) ** (i / (N - 1))`` (one actor: ``temperature_end``), so
    actor 0 ends the greediest and actor N-1 explores ``1 + actor_spread`` times hotter.
    """
    if num_actors < 1:
        raise ValueError(f"num_actors must be >= 1, got {num_actors}")
    if not 0 <= actor_index < num_actors:
        raise ValueError(f"actor_index must be in [0, {num_actors}), got {actor_index}")
    frac = actor_index / (num_actors - 1) if num_actors > 1 else 0.0
    end = cfg.temperature_end * (1.0 + cfg.actor_spread) ** frac
    return TemperatureSchedule(cfg.temperature_start, end, cfg.decay_steps)
