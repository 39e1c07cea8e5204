"""Greedy evaluation episodes on the real scenario (the paper's protocol: tests of 30 episodes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from common.acting import VectorActor
from common.config import Config
from common.wire import EpisodeRecord


@dataclass(frozen=True)
class EvalSummary:
    episodes: int
    success_rate: float
    mean_steps: float
    mean_tics: float
    mean_score: float

    @classmethod
    def of(cls, results: list[EpisodeRecord]) -> EvalSummary:
        if not results:
            raise ValueError("no finished (non-aborted) episodes to summarise")
        return cls(
            episodes=len(results),
            success_rate=float(np.mean([r.success for r in results])),
            mean_steps=float(np.mean([r.steps for r in results])),
            mean_tics=float(np.mean([r.tics for r in results])),
            mean_score=float(np.mean([r.score for r in results])),
        )


def evaluate(
    cfg: Config, state_dict: dict[str, torch.Tensor] | None, episodes: int = 30, seed: int = 12345
) -> list[EpisodeRecord]:
    """Play ``episodes`` greedy episodes with the given weights (None: the untrained network)."""
    actor = VectorActor(cfg, actor_id="eval", seed=seed, eval_only=True)
    if state_dict is not None:
        actor.load_weights(state_dict, version=1)
    results: list[EpisodeRecord] = []
    try:
        while len(results) < episodes:
            _, finished = actor.step()
            results += [r for r in finished if not r.aborted]
    finally:
        actor.close()
    return results[:episodes]


def random_policy_baseline(cfg: Config, episodes: int = 30, seed: int = 12345) -> list[EpisodeRecord]:
    """Uniformly random actions: the yardstick a trained agent must clearly beat."""
    from common.env import DoomBasicEnv

    env = DoomBasicEnv(cfg.env, seed=seed)
    rng = np.random.default_rng(seed)
    results = []
    try:
        for episode in range(episodes):
            env.reset()
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(int(rng.integers(3)))
                done = terminated or truncated
            results.append(
                EpisodeRecord(
                    "random",
                    episode,
                    bool(info["success"]),
                    info["steps"],
                    info["tics"],
                    info["score"],
                    0,
                    "eval",
                    cfg.env.noise_sigma,
                    bool(info["aborted"]),
                    0.0,
                    0.0,
                )
            )
    finally:
        env.close()
    return results
