"""The monitor as a real process behind a real router, over real Zenoh on loopback.

A router and a monitor run as subprocesses on a free port; this test process publishes episodes
(train, eval and malformed ones) and learner stats from its own client session and reads the summary
back from its key; a third process holds a liveliness token and is SIGKILLed. Nothing is forked from a
process that holds a session: every child is a fresh interpreter (fork + exec).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import pytest
from processes import Procs, wait_for, wait_port

from common.config import NetConfig
from common.wire import codec, keys, schema
from common.wire.schema import EpisodeRecord, LearnerStats, Mode
from services import bus

RUN = "montest"

HOLDER = """
import sys, time
from common.config import NetConfig
from services import bus
run, endpoint = sys.argv[1], sys.argv[2]
session = bus.open_session(NetConfig(run=run, connect=[endpoint], connect_timeout_s=10))
presence = bus.Presence(session, run, "actor", "holder", period_s=0.2)
print("ready", flush=True)
while True:
    presence.beat(env_steps=500, steps_per_s=40.0)
    time.sleep(0.05)
"""


class LatestSummary:
    """Subscriber callback keeping the newest decoded summary; :meth:`wait` polls a predicate on it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.value: dict[str, Any] | None = None
        self.encodings: set[str] = set()

    def __call__(self, sample: Any) -> None:
        summary = codec.decode_summary(sample.payload.to_bytes())
        with self._lock:
            self.value = summary
            self.encodings.add(str(sample.encoding))

    def wait(
        self, pred: Callable[[dict[str, Any]], bool], what: str, procs: Procs, timeout: float = 15.0
    ) -> dict:
        def matching() -> dict[str, Any] | None:
            with self._lock:
                value = self.value
            return value if value is not None and pred(value) else None

        return wait_for(
            matching, f"a summary with {what}", timeout, logs=lambda: f"last: {self.value}\n{procs.logs()}"
        )


def episode(
    n: int, mode: Mode, success: bool, steps: int, score: float, aborted: bool = False
) -> EpisodeRecord:
    return EpisodeRecord(
        actor="a1",
        episode=n,
        success=success,
        steps=steps,
        tics=4 * steps,
        score=score,
        policy_version=n,
        mode=mode,
        aborted=aborted,
        temperature=0.1,
        time=time.time(),
    )


@pytest.mark.timeout(120)
def test_monitor_summarises_what_it_was_sent(procs: Procs, tmp_path: Path) -> None:
    endpoint = bus.free_tcp_endpoint()
    run_dir = tmp_path / "run"
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    wait_port(endpoint)
    monitor_args = [
        "-m",
        "services.monitor",
        "--connect",
        endpoint,
        "--run",
        RUN,
        "--run-dir",
        str(run_dir),
        "--set",
        "monitor.period_s=0.1",
        "--set",
        "monitor.print_period_s=0.5",
    ]
    monitor = procs.start("monitor", *monitor_args)
    holder = procs.start("holder", "-c", HOLDER, RUN, endpoint)

    with bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=10)) as session:
        latest = LatestSummary()
        sub = session.declare_subscriber(keys.summary(RUN), latest)
        s = latest.wait(
            lambda s: s["actors_alive"] == 1 and s["actors"]["holder"]["env_steps"] == 500,
            "the token holder alive and beating",
            procs,
        )
        assert s["actors"]["holder"]["state"] == "alive" and s["run"] == RUN

        episodes = bus.json_publisher(session, keys.episode(RUN, "a1"), block=True)
        sent = [
            episode(0, "train", True, 20, 80.0),
            episode(1, "train", False, 75, -300.0),
            episode(2, "train", True, 30, 60.0),
            episode(3, "train", False, 10, -50.0, aborted=True),
            episode(4, "eval", True, 15, 90.0),
            episode(5, "eval", True, 25, 70.0),
        ]
        for rec in sent:
            episodes.put(codec.encode_episode(rec))
        episodes.put(b"{not json")  # malformed
        episodes.put(codec.encode_stats(LearnerStats(updates=1)))  # the wrong kind on the episode key
        session.put(keys.episode(RUN, "a2"), codec.encode_episode(sent[0]))  # a1's episode on a2's key
        stats = LearnerStats(
            updates=120,
            updates_per_s=6.0,
            policy_version=12,
            loss=0.02,
            mean_q=0.5,
            replay_size=640,
            policy_lag=1.5,
            rejected_messages=1,
        )
        session.put(keys.stats(RUN), codec.encode_stats(stats))

        def everything_counted(s: dict) -> bool:
            counts = (
                s["train"]["episodes"],
                s["eval"]["episodes"],
                s["rejected_messages"],
                s["learner"]["updates"],
            )
            return counts == (3, 2, 4, 120)

        s = latest.wait(everything_counted, "every message counted", procs)
        tr, ev = s["train"], s["eval"]
        assert tr["aborted"] == 1 and tr["window_episodes"] == 3
        assert tr["success_rate"] == pytest.approx(2 / 3) and tr["mean_score"] == pytest.approx(-160 / 3)
        assert tr["mean_steps"] == pytest.approx(125 / 3) and tr["mean_tics"] == pytest.approx(500 / 3)
        assert ev["success_rate"] == 1.0 and ev["mean_score"] == 80.0 and ev["mean_steps"] == 20.0
        assert s["learner"]["policy_version"] == 12 and s["learner"]["loss"] == 0.02
        assert s["learner"]["replay_size"] == 640 and s["policy_lag"] == 1.5
        assert s["monitor"]["rejected_messages"] == 3 and s["monitor"]["reject_reasons"] == {"episode": 3}
        assert s["env_steps"] == 500 and s["actors"]["a1"]["episodes"] == 6
        assert latest.encodings == {"application/json"}
        assert monitor.poll() is None, "the monitor died on a malformed message"

        replies = list(session.get(keys.summary(RUN), timeout=5.0))
        ok = replies[0].ok if replies else None
        assert ok is not None and codec.decode_summary(ok.payload.to_bytes())["train"]["episodes"] == 3

        holder.kill()  # SIGKILL: its liveliness token goes with its connection
        holder.wait()
        s = latest.wait(lambda s: s["actors_alive"] == 0, "the killed holder gone", procs, timeout=10)
        assert s["actors"]["holder"]["state"] == "gone" and not s["actors"]["holder"]["alive"]

        body = json.loads((run_dir / "summary.json").read_text())
        assert body["v"] == schema.SCHEMA_VERSION and body["train"]["episodes"] == 3 and body["run"] == RUN
        rows = (run_dir / "episodes.csv").read_text().splitlines()
        assert len(rows) == 1 + len(sent) and rows[0].startswith("actor,episode,success")

        assert procs.stop("monitor", timeout=10.0) == 0
        procs.start("monitor", *monitor_args)  # resumes from RUN_DIR
        s = latest.wait(lambda s: s["monitor"]["restored_episodes"] == 6, "restored episodes", procs)
        assert s["train"]["episodes"] == 3 and s["eval"]["episodes"] == 2
        assert s["eval"]["mean_score"] == 80.0 and s["rejected_messages"] == 0  # a fresh count
        del sub


# ------------------------------------------------------------------------------------------ without Zenoh


def test_net_flags_become_config_overrides() -> None:
    import argparse

    from common.config import load_config
    from services import flags

    parser = argparse.ArgumentParser()
    flags.add_net_flags(parser)
    flags.add_net_flags(parser)  # twice is a no-op
    args = parser.parse_args(["--connect", "tcp/h1:7447", "--connect", "tcp/h2:7447", "--run", "123"])
    cfg = load_config(overrides=flags.net_overrides(args), environ={})
    assert cfg.net.connect == ["tcp/h1:7447", "tcp/h2:7447"] and cfg.net.run == "123" and cfg.net.listen == []
    assert flags.net_overrides(parser.parse_args([])) == []


def test_zenoh_config_checks_its_arguments() -> None:
    bus.zenoh_config("router", [], ["tcp/127.0.0.1:7447"])
    bus.zenoh_config("client", ["tcp/127.0.0.1:7447"], [], connect_timeout_s=-1)
    with pytest.raises(ValueError, match="connect endpoint"):
        bus.zenoh_config("client", [], [])
    with pytest.raises(ValueError, match="mode"):
        bus.zenoh_config("server", [], [])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tcp/HOST:PORT"):
        bus.zenoh_config("client", ["localhost"], [])
    assert bus.free_tcp_endpoint().startswith("tcp/127.0.0.1:")
    keys.check_name("id", bus.process_id("actor"))


def test_service_main_reports_a_bad_config(capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import service_main
    from services.monitor import add_arguments, run

    assert service_main("monitor", add_arguments, run, ["--set", "monitor.window=0"]) == 2
    assert "monitor.window" in capsys.readouterr().err


def test_core_counts_bad_messages_and_keeps_going(tmp_path: Path) -> None:
    from common.config import load_config
    from services.monitor.service import Inbound, MonitorCore

    cfg = load_config(overrides=[f"net.run={RUN}"], environ={})
    core = MonitorCore(cfg, tmp_path, now=0.0)
    rec = episode(0, "eval", True, 10, 75.0)
    other = msgspec.structs.replace(episode(1, "eval", True, 10, 5.0), scenario="defend_the_center")
    beat = schema.Heartbeat("actor", "a1", env_steps=40)
    for item in [
        Inbound("episode", keys.episode(RUN, "a1"), codec.encode_episode(rec)),
        Inbound("episode", keys.episode(RUN, "a1"), b"\x00\xff"),
        Inbound("episode", keys.episode(RUN, "a1"), codec.encode_episode(other)),  # not this run's scenario
        Inbound("heartbeat", keys.heartbeat(RUN, "actor", "a1"), codec.encode_heartbeat(beat)),
        Inbound("heartbeat", keys.heartbeat(RUN, "actor", "a2"), codec.encode_heartbeat(beat)),  # wrong key
        Inbound("stats", keys.stats(RUN), codec.encode_episode(rec)),  # wrong kind
        Inbound("alive", keys.alive(RUN, "actor", "a1"), b""),
        Inbound("alive", "ncpdoom/other/alive/actor", b""),  # not a liveliness key
        Inbound("mystery", "x", b""),
    ]:
        core.handle(item, now=1.0)
    s = core.summary(now=2.0)
    assert s["eval"]["episodes"] == 1 and s["actors_alive"] == 1 and s["env_steps"] == 40
    assert s["rejected_messages"] == 6
    assert s["monitor"]["reject_reasons"] == {
        "episode": 2,
        "heartbeat": 1,
        "stats": 1,
        "alive": 1,
        "mystery": 1,
    }
    core.write(s)
    core.close()
    assert json.loads((tmp_path / "summary.json").read_text())["eval"]["mean_score"] == 75.0
    assert len((tmp_path / "episodes.csv").read_text().splitlines()) == 2
