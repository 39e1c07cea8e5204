"""The ncp model learns the real basic scenario in one process within a few minutes of CPU.

Deterministic: a fixed budget of environment steps (not of time), seeded ViZDoom, numpy and torch,
one torch thread. The thresholds below leave a wide margin under what the trained greedy policy
reaches and above what a random policy scores (the figures are in docs/results/).
"""

from __future__ import annotations

import pytest

from common.agent.evaluation import EvalSummary, evaluate, random_policy_baseline
from common.config import load_config
from common.learning.drqn import policy_state
from common.learning.serial import SerialTrainer

pytestmark = pytest.mark.slow


def test_ncp_beats_random_policy_clearly(tmp_path) -> None:
    # Replay ratio 8: 1,000 updates in 20,000 steps, the budget this test was sized with; basic's stored
    # settings (ratio 6, lr 2e-3) are what `ncpdoom up` solves fastest with (docs/performance.md).
    cfg = load_config(overrides=["model.name=ncp", "learn.replay_ratio=8"], environ={})
    trainer = SerialTrainer(cfg, run_dir=tmp_path)
    result = trainer.run(max_steps=20_000)
    assert result.updates > 500

    trained = EvalSummary.of(evaluate(cfg, policy_state(trainer.learner.online), episodes=30, seed=777))
    random = EvalSummary.of(random_policy_baseline(cfg, episodes=30, seed=777))
    print(f"trained: {trained}\nrandom: {random}")
    assert random.mean_score < -50 and random.success_rate < 0.8
    assert trained.success_rate >= 0.9
    assert trained.mean_score >= 20.0
    assert trained.mean_steps < 30.0
    assert (tmp_path / "checkpoints" / "latest.pt").is_file()
