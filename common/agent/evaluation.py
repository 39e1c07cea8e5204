"""Greedy evaluation episodes on the real scenario (the paper's protocol: tests of 30 episodes).

:func:`run_tests` is the one evaluation path of ``ncpdoom eval`` and ``ncpdoom compare``: any
:class:`Policy` (a trained :class:`ModelPolicy`, or the scripted :class:`AimPolicy` that checks the
evaluator against ground truth) plays ``tests`` tests of ``episodes`` episodes, noise included when
``noise_sigma`` > 0 (added to the raw frame inside the environment, the paper's state node).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from common.agent.acting import VectorActor
from common.agent.eval_json import check_eval_json as check_eval_json  # the eval JSON's check, re-exported
from common.agent.models import RecurrentQNet
from common.config import Config, EnvConfig
from common.env.doom import DoomEnv, noise_spec
from common.metrics.run_metrics import score_decimals
from common.wire.schema import EpisodeRecord


@dataclass(frozen=True)
class EvalSummary:
    episodes: int
    success_rate: float
    mean_steps: float
    mean_tics: float
    mean_score: float
    mean_kills: float = 0.0
    mean_health: float = 0.0  # the player's health at the episode's end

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
            mean_kills=float(np.mean([r.kills for r in results])),
            mean_health=float(np.mean([r.health for r in results])),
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
    env = DoomEnv(cfg.env, seed=seed)
    rng = np.random.default_rng(seed)
    results = []
    try:
        for episode in range(episodes):
            env.reset()
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(int(rng.integers(env.num_actions)))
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
                    int(info["kills"]),
                    float(info["health"]),
                    cfg.env.scenario,
                )
            )
    finally:
        env.close()
    return results


# ------------------------------------------------------------------------------------------------
# The paper's performance and noise tests (``ncpdoom eval``): any policy, one evaluation path.


class Policy(Protocol):
    """What the evaluation loop drives: one action per frame, state reset at each episode start."""

    name: str

    def reset(self) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int: ...


class ModelPolicy:
    """A Q-network played greedily (argmax Q), its recurrent state carried through the episode."""

    def __init__(self, model: RecurrentQNet, name: str = "model") -> None:
        self.model = model.eval()
        self.name = name
        self.state = model.initial_state(1)
        self.last_q = np.zeros(model.num_actions, dtype=np.float32)

    def reset(self) -> None:
        self.state = self.model.initial_state(1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        q, self.state = self.model(torch.from_numpy(np.ascontiguousarray(obs))[None, None], self.state)
        self.last_q = q[0, 0].numpy()
        return int(np.argmax(self.last_q))


class AimPolicy:
    """Scripted ground truth: strafe towards the monster (the game's own object positions), shoot when
    it is within ``tolerance`` map units of the view axis. Needs an env with ``track_objects``."""

    name = "scripted-aim"
    needs_objects = True

    def __init__(self, tolerance: float = 30.0) -> None:
        self.tolerance = tolerance

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        offset = info.get("monster_offset")
        if offset is None:
            if "monster_offset" not in info:
                raise ValueError("AimPolicy needs an environment made with track_objects=True")
            return 2
        if abs(offset) < self.tolerance:
            return 2
        return 0 if offset > 0 else 1  # + is left of the view axis: strafe left


Observer = Callable[[DoomEnv, np.ndarray, dict[str, Any]], None]


def play_episodes(
    env_cfg: EnvConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    *,
    test: int = 0,
    observer: Observer | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    track_objects: bool | None = None,
) -> list[EpisodeRecord]:
    """Play ``episodes`` finished episodes on one environment seeded ``seed`` (the monster's spawns and
    the noise both follow it). ``observer(env, obs, info)`` sees every frame the policy is given, before
    it acts; an episode the engine aborted is replayed, not counted."""
    if track_objects is None:
        track_objects = bool(getattr(policy, "needs_objects", False))
    env = DoomEnv(env_cfg, seed=seed, track_objects=track_objects)
    results: list[EpisodeRecord] = []
    try:
        while len(results) < episodes:
            obs, info = env.reset()
            policy.reset()
            done = False
            while not done:
                if observer is not None:
                    observer(env, obs, info)
                obs, _, terminated, truncated, info = env.step(policy.act(obs, info))
                done = terminated or truncated
            if info["aborted"]:
                continue
            record = EpisodeRecord(
                actor=policy.name,
                episode=len(results),
                success=bool(info["success"]),
                steps=int(info["steps"]),
                tics=int(info["tics"]),
                score=float(info["score"]),
                policy_version=test,
                mode="eval",
                noise_sigma=float(env_cfg.noise_sigma),
                kills=int(info["kills"]),
                health=float(info["health"]),
                scenario=env_cfg.scenario,
            )
            results.append(record)
            if on_episode is not None:
                on_episode(record)
    finally:
        env.close()
    return results


def sample_std(values: list[float] | list[int]) -> float | None:
    """The sample standard deviation (ddof 1), the one ``±`` of every report; None below two values."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


SUMMARY_FIELDS = (
    "episodes",
    "success_rate",
    "mean_steps",
    "mean_tics",
    "mean_score",
    "mean_kills",
    "mean_health",
)


@dataclass(frozen=True)
class EvalReport:
    """The paper's protocol: ``tests`` tests of ``episodes`` greedy episodes each."""

    checkpoint: str
    model: str
    noise_sigma: float
    seed: int
    tests: list[list[EpisodeRecord]]
    extra: dict[str, Any] = field(default_factory=dict)

    def test_summaries(self) -> list[EvalSummary]:
        return [EvalSummary.of(t) for t in self.tests]

    @property
    def overall(self) -> EvalSummary:
        return EvalSummary.of([r for t in self.tests for r in t])

    def spread(self) -> dict[str, float | None]:
        """Sample std (ddof 1) of each figure over the test means (the paper's error bars); None for
        one test."""
        sums = self.test_summaries()
        return {f: sample_std([getattr(s, f) for s in sums]) for f in SUMMARY_FIELDS[1:]}

    def to_json(self) -> dict[str, Any]:
        def fields_of(s: EvalSummary) -> dict[str, Any]:
            return {f: getattr(s, f) for f in SUMMARY_FIELDS}

        tests = []
        for i, (t, s) in enumerate(zip(self.tests, self.test_summaries())):
            tests.append(
                {
                    **fields_of(s),
                    "seed": self.seed + i,
                    "std_steps": sample_std([r.steps for r in t]),
                    "std_score": sample_std([r.score for r in t]),
                }
            )
        return {
            "checkpoint": self.checkpoint,
            "model": self.model,
            "noise_sigma": self.noise_sigma,
            "tests": tests,
            "overall": fields_of(self.overall),
            "spread": self.spread(),
            "seed": self.seed,
            "episodes": [
                {
                    "test": i,
                    "success": r.success,
                    "steps": r.steps,
                    "tics": r.tics,
                    "score": r.score,
                    "kills": r.kills,
                    "health": r.health,
                }
                for i, t in enumerate(self.tests)
                for r in t
            ],
            **self.extra,
        }

    def table(self) -> str:
        """Per test and overall, the overall row with the spread (sample std) over the test means."""
        cols = ("success", "mean steps", "mean tics")
        head = f"{'test':>7} {'episodes':>8} " + " ".join(f"{c:>15}" for c in cols) + f" {'mean score':>17}"
        lines = [head]
        tests = self.test_summaries()
        o, sp = self.overall, self.spread()
        d = score_decimals(max(abs(t.mean_score) for t in [o, *tests]))
        for i, s in enumerate(tests):
            lines.append(
                f"{i + 1:>7} {s.episodes:>8} {s.success_rate:>15.3f} {s.mean_steps:>15.2f} "
                f"{s.mean_tics:>15.1f} {s.mean_score:>17.{d}f}"
            )

        def pm(value: float, field: str, width: int, digits: int) -> str:
            std = sp[field]
            return f"{value:>{width}.{digits}f} ± {'-' if std is None else f'{std:.{digits}f}':<{width - 2}}"

        lines.append(
            f"{'overall':>7} {o.episodes:>8} {pm(o.success_rate, 'success_rate', 7, 3)} "
            f"{pm(o.mean_steps, 'mean_steps', 7, 2)} {pm(o.mean_tics, 'mean_tics', 7, 1)} "
            f"{pm(o.mean_score, 'mean_score', 8, d)}"
        )
        n = len(tests)
        lines.append(f"(±: sample std, ddof 1, of the {n} test means)" if n > 1 else "(±: none for one test)")
        return "\n".join(lines)


def run_tests(
    env_cfg: EnvConfig,
    policy: Policy,
    *,
    tests: int = 5,
    episodes: int = 30,
    seed: int = 0,
    checkpoint: str = "",
    model: str = "",
    progress: bool = False,
    observer: Observer | None = None,
    extra: dict[str, Any] | None = None,
) -> EvalReport:
    """The paper's performance (``noise_sigma`` 0) or noise test (50): test ``i`` plays ``episodes``
    greedy episodes on an environment seeded ``seed + i``."""
    if tests < 1 or episodes < 1:
        raise ValueError(f"tests and episodes must be >= 1, got {tests} and {episodes}")
    # disable=None: a bar on a terminal only; into a log file it would write one line per episode
    bar = tqdm(
        total=tests * episodes,
        desc=f"eval sigma {env_cfg.noise_sigma:g}",
        unit="ep",
        disable=None if progress else True,
    )
    played: list[list[EpisodeRecord]] = []
    wins = done = 0

    def tick(record: EpisodeRecord) -> None:
        nonlocal wins, done
        wins, done = wins + record.success, done + 1
        bar.update()
        bar.set_postfix(test=len(played) + 1, success=f"{wins / done:.2f}", score=f"{record.score:.0f}")

    try:
        for i in range(tests):
            played.append(
                play_episodes(env_cfg, policy, episodes, seed + i, test=i, observer=observer, on_episode=tick)
            )
    finally:
        bar.close()
    info = {
        "scenario": env_cfg.scenario,
        "episodes_per_test": episodes,
        "frame_skip": env_cfg.frame_skip,
        "resolution": env_cfg.resolution,
        "noise": noise_spec(env_cfg),  # where the noise went: the paper's 320x240 RGB24 state by default
        "frame_source": env_cfg.frame_source,
    }
    return EvalReport(
        checkpoint, model or policy.name, float(env_cfg.noise_sigma), seed, played, {**info, **(extra or {})}
    )
