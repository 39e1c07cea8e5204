"""Remote mode learns basic like local mode: `ncpdoom up --inference remote` trains ncp to a solved policy.

The whole system in real processes (router, learner, `infer`, two thin actors that only step the game,
monitor), stopped by `--until-score` or its time limit, then the checkpoint judged by the same greedy
evaluation and thresholds as tests/learning/test_learning_ncp.py (30 episodes, seeded). Distributed training
is
not step-for-step reproducible (message timing decides what the learner sees first), so the bar is the
local test's wide-margin one, not the score `--until-score` asks for.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from processes import Procs

from common.agent.evaluation import EvalSummary, evaluate
from services.bus import free_tcp_endpoint
from services.experiments.sources import from_checkpoint

pytestmark = pytest.mark.slow


def test_remote_mode_solves_basic(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    up = ["-m", "services.cli", "up", "--inference", "remote", "--actors", "2", "--model", "ncp"]
    up += ["--run-dir", str(run_dir), "--router", free_tcp_endpoint(), "--print-every", "30"]
    up += ["--until-score", "60", "--max-minutes", "10"]
    up += ["--set", "monitor.http_port=0", "--set", "learn.seed=0", "--set", "actor.seed=0"]
    try:
        code = procs.start("up", *up).wait(timeout=13 * 60)
    finally:
        procs.stop_all()
    log = procs.log("up")
    print(log[-3000:])
    assert code == 0, log[-3000:]
    children = {p.stem: p.read_text(errors="replace") for p in (run_dir / "logs").glob("*.log")}
    assert "infer ready" in children.get("infer", ""), sorted(children)
    actor_logs = [text for name, text in children.items() if name.startswith("actor-")]
    assert actor_logs and all("remote inference over" in text for text in actor_logs)

    loaded = from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    trained = EvalSummary.of(evaluate(loaded.cfg, loaded.model.state_dict(), episodes=30, seed=777))
    print(f"remote-trained ncp, greedy: {trained}")
    assert trained.success_rate >= 0.9
    assert trained.mean_score >= 20.0
    assert trained.mean_steps < 30.0
