"""Everything in one process: actor, replay and learner in one loop.

A debugging aid and the home of the single-process learning test. It shares every line of the core
(:class:`~common.agent.acting.VectorActor`, :class:`~common.learning.replay.SequenceReplay`,
:class:`~common.learning.drqn.DRQNLearner`) with the distributed service; only the transport differs.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.agent.acting import VectorActor
from common.agent.models import build_model
from common.config import Config
from common.learning.checkpoint import save_run_checkpoint
from common.learning.drqn import DRQNLearner, policy_state
from common.learning.replay import SequenceReplay
from common.wire.schema import EpisodeRecord


@dataclass
class SerialResult:
    env_steps: int
    updates: int
    seconds: float
    episodes: list[EpisodeRecord] = field(default_factory=list)

    def window(self, mode: str, n: int = 100) -> list[EpisodeRecord]:
        return [e for e in self.episodes if e.mode == mode and not e.aborted][-n:]

    def describe(self) -> str:
        lines = [f"{self.env_steps} env steps, {self.updates} updates in {self.seconds:.0f} s"]
        for mode in ("train", "eval"):
            w = self.window(mode)
            if w:
                lines.append(
                    f"{mode}: last {len(w)} episodes: success {np.mean([e.success for e in w]):.2f}, "
                    f"score {np.mean([e.score for e in w]):.1f}, steps {np.mean([e.steps for e in w]):.1f}"
                )
        return "\n".join(lines)


class SerialTrainer:
    def __init__(self, cfg: Config, run_dir: str | Path | None = None, progress: bool = False) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir) if run_dir else None
        self.progress = progress
        torch.manual_seed(cfg.learn.seed)
        torch.set_num_threads(cfg.learn.threads)
        online = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
        self.learner = DRQNLearner(online, cfg.learn, cfg.replay.burn_in, cfg.replay.priority_eta)
        actor_model = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
        self.actor = VectorActor(cfg, seed=cfg.actor.seed, model=actor_model)
        self.actor.load_weights(policy_state(online), version=1)
        self.replay = SequenceReplay.from_config(
            cfg.replay,
            cfg.env.frame_size,
            online.state_size,
            seed=cfg.learn.seed,
            num_actions=cfg.env.num_actions,
        )
        self.publish_period = 10  # updates between weight copies to the actor

    def run(
        self,
        max_steps: int | None = None,
        max_minutes: float | None = None,
        until_score: float | None = None,
        window: int = 30,
    ) -> SerialResult:
        cfg = self.cfg
        start = time.monotonic()
        result = SerialResult(0, 0, 0.0)
        steps_per_update = cfg.learn.batch_size * cfg.replay.seq_len / cfg.learn.replay_ratio
        recent_eval: collections.deque[float] = collections.deque(maxlen=window)
        bar = tqdm(total=max_steps, disable=not self.progress, unit="step", dynamic_ncols=True)
        trained_credit = 0.0
        last = {}
        try:
            while True:
                sequences, episodes = self.actor.step()
                for seq in sequences:
                    self.replay.add(seq)
                n = len(self.actor.envs)
                result.env_steps += n
                bar.update(n)
                result.episodes += episodes
                recent_eval.extend(e.score for e in episodes if e.mode == "eval" and not e.aborted)
                if len(self.replay) >= cfg.replay.min_size:
                    trained_credit += n
                    while trained_credit >= steps_per_update:
                        trained_credit -= steps_per_update
                        batch = self.replay.sample(cfg.learn.batch_size)
                        last = self.learner.update(batch)
                        if cfg.replay.prioritized:
                            self.replay.update_priorities(batch.indices, last["priorities"])
                        if self.learner.updates % self.publish_period == 0:
                            self.actor.load_weights(
                                policy_state(self.learner.online), self.learner.updates + 1
                            )
                if episodes and self.progress:
                    train = result.window("train", window)
                    bar.set_postfix(
                        upd=self.learner.updates,
                        train=f"{np.mean([e.score for e in train]):.0f}" if train else "-",
                        eval=f"{np.mean(recent_eval):.0f}" if recent_eval else "-",
                        T=f"{self.actor.temperature:.2f}",
                        loss=f"{last.get('loss', float('nan')):.4f}",
                    )
                elapsed = time.monotonic() - start
                if max_steps is not None and result.env_steps >= max_steps:
                    break
                if max_minutes is not None and elapsed >= 60 * max_minutes:
                    break
                if (
                    until_score is not None
                    and len(recent_eval) == window
                    and np.mean(recent_eval) >= until_score
                ):
                    break
        finally:
            bar.close()
        result.updates = self.learner.updates
        result.seconds = time.monotonic() - start
        if self.run_dir is not None:
            self.save(result)
        return result

    def save(self, result: SerialResult) -> Path:
        assert self.run_dir is not None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg.save(self.run_dir / "config.json")
        state = self.learner.state_dict()
        state["counters"].update(
            env_steps=result.env_steps,
            policy_version=self.learner.updates + 1,
            scenario=self.cfg.env.scenario,
            num_actions=self.cfg.env.num_actions,
        )
        return save_run_checkpoint(self.run_dir, **state, config=self.cfg.to_dict())
