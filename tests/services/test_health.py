"""``ncpdoom health`` means alive: a token and a beating main loop (services/health.py).

A real router and a real learner, each its own process on loopback. The learner's main thread is then
frozen by the kernel (tests/freeze.py: ptrace stops that one thread) while its Zenoh threads run on and
keep its session and liveliness token: health, which said healthy before, must say unhealthy within
``monitor.stale_after_s`` (plus the time to start the check), with the token still there; and healthy
again once the thread runs.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import freeze
import pytest
import zenoh
from helpers import cheap, set_args
from processes import REPO, Procs, child_env, routed_client, wait_for

from common.wire import keys

RUN = "healthtest"
STALE_S = 3.0  # monitor.stale_after_s for the checks: the age at which a heartbeat means a hung loop
SETTINGS = cheap(RUN, monitor={"stale_after_s": STALE_S})


class Learner:
    def __init__(self, procs: Procs, endpoint: str, session: zenoh.Session) -> None:
        self.procs, self.endpoint, self.session = procs, endpoint, session

    @property
    def pid(self) -> int:
        return self.procs.procs["learner"].pid

    def health(self, *extra: str) -> tuple[int, str, float]:
        """Run ``python -m services.health`` for the learner: (exit status, its line, seconds taken)."""
        argv = [sys.executable, "-m", "services.health", "--connect", self.endpoint, *set_args(SETTINGS)]
        t0 = time.monotonic()
        done = subprocess.run(
            [*argv, "--role", "learner", "--id", "learner", *extra],
            cwd=REPO,
            env=child_env(self.procs.tag),
            capture_output=True,
            text=True,
            timeout=60,
        )
        return done.returncode, (done.stdout + done.stderr).strip(), time.monotonic() - t0

    def token_present(self) -> bool:
        replies = self.session.liveliness().get(keys.alive(RUN, "learner", "learner"), timeout=5)
        return any(r.ok is not None for r in replies)


@pytest.fixture
def learner(tmp_path: Path) -> Iterator[Learner]:
    with routed_client(tmp_path, RUN) as (procs, endpoint, session):
        one = Learner(procs, endpoint, session)
        args = ["-m", "services.learner", "--connect", endpoint, "--run-dir", str(tmp_path / "run")]
        procs.start("learner", *args, *set_args(SETTINGS))
        wait_for(one.token_present, "the learner's liveliness token", 120, procs.logs)
        yield one


@pytest.mark.timeout(300)
def test_a_learner_whose_main_loop_hangs_is_unhealthy_while_its_token_stays(learner: Learner) -> None:
    if (why := freeze.unavailable()) is not None:
        pytest.skip(why)
    code, line, took = learner.health()
    assert code == 0 and line.startswith("healthy: learner/learner alive and beating"), line
    assert took < STALE_S + 10  # a beat comes every net.heartbeat_period_s (1 s): no waiting for the age
    print(f"health-figure healthy_check_s = {took:.2f}")
    with freeze.frozen(learner.pid):
        hung = time.monotonic()
        assert freeze.thread_state(learner.pid, learner.pid) == "t"  # the main thread, stopped
        code, line, took = learner.health()
        assert code == 1, line
        assert line == (
            f"unhealthy: learner/learner holds its liveliness token at router {learner.endpoint} but sent "
            f"no heartbeat in {STALE_S:g} s (its main loop is hung)"
        )
        assert took >= STALE_S and time.monotonic() - hung < STALE_S + 15  # within stale_after_s (+start)
        print(f"health-figure hung_check_s = {took:.2f} (stale_after_s {STALE_S:g})")
        assert learner.token_present()  # the session is up: a token alone would have said healthy
        assert learner.procs.procs["learner"].poll() is None
        assert learner.health("--max-age", "1")[0] == 1  # the flag overrides the config's age
    code, line, _ = learner.health()
    assert code == 0 and line.startswith("healthy: "), line  # beating again
    assert "Traceback" not in learner.procs.log("learner")
