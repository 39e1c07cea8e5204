"""``/metrics``: the monitor's figures for Prometheus, scraped over HTTP from a real monitor.

A real router and monitor run as processes on free ports; this test process publishes what an actor
and a learner would (tokens, heartbeats, episodes, learner stats with the limiter's figures) and some
junk (malformed and oversized episodes) over Zenoh, then scrapes ``/metrics`` in both exposition formats,
parses each with prometheus_client's own parsers, and checks every figure against ``/summary.json`` of
the same summary. The pieces without a network (a dashboard in this process) come first.
"""

from __future__ import annotations

import http.client
import json
import math
import re
import shutil
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest
from processes import Procs, wait_for, wait_port
from prometheus_client.openmetrics.parser import text_string_to_metric_families as parse_openmetrics
from prometheus_client.parser import text_string_to_metric_families as parse_text

from common.config import NetConfig, load_config
from common.metrics import run_metrics
from common.wire import codec, keys, limits, schema
from services import bus
from services.monitor import prometheus
from services.monitor.dashboard import Dashboard

REPO = Path(__file__).resolve().parents[2]
RUN = "promtest"
OPENMETRICS = "application/openmetrics-text; version=1.0.0,text/plain;version=0.0.4;q=0.5,*/*;q=0.1"

Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def get(port: int, path: str, accept: str | None = None, method: str = "GET") -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, headers={"Accept": accept} if accept else {})
        r = conn.getresponse()
        return r.status, r.getheader("Content-Type", ""), r.read()
    finally:
        conn.close()


def samples(families: Iterable[Any]) -> Samples:
    """(sample name, labels) -> value of every sample of parsed families."""
    return {(s.name, frozenset(s.labels.items())): s.value for f in families for s in f.samples}


def value(got: Samples, name: str, **labels: str) -> float | None:
    return got.get((name, frozenset({"run": RUN, **labels}.items())))


def by_label(got: Samples, name: str, label: str, **fixed: str) -> dict[str, float]:
    """label value -> value of the samples of ``name`` that carry ``fixed`` and ``label``."""
    out = {}
    for (n, labels), v in got.items():
        d = dict(labels)
        if n == name and label in d and all(d.get(k) == w for k, w in {"run": RUN, **fixed}.items()):
            out[d[label]] = v
    return out


def scrape(port: int, accept: str | None) -> tuple[str, str]:
    status, content_type, body = get(port, "/metrics", accept)
    assert status == 200, body
    return content_type, body.decode()


# ------------------------------------------------------------------------------------------ without Zenoh


def test_names_follow_the_conventions_and_the_docs_list_every_one() -> None:
    docs = (REPO / "docs" / "dashboard.md").read_text()
    for name, spec in prometheus.METRICS.items():
        full = prometheus.exposed_name(name)
        assert re.fullmatch(r"ncpdoom_[a-z_]+", full), full
        assert (spec.kind == "counter") == full.endswith("_total"), full
        assert not spec.unit or full.endswith(f"_{spec.unit}"), full
        assert f"`{full}`" in docs, f"{full} is not in docs/dashboard.md's /metrics table"
    assert "`/metrics`" in docs


def test_before_the_first_summary_only_the_run_is_shown_and_nulls_have_no_sample() -> None:
    dash = Dashboard("127.0.0.1", 0, RUN, 0.1, scenario="defend_the_center")
    assert dash.start()
    try:
        content_type, text = scrape(dash.port, None)
        assert content_type.startswith("text/plain; version=0.0.4")
        got = samples(parse_text(text))
        assert got == {
            ("ncpdoom_run_info", frozenset({"run": RUN, "scenario": "defend_the_center"}.items())): 1
        }
        status, _, body = get(dash.port, "/metrics", method="HEAD")
        assert status == 200 and body == b""

        figures = {
            "episodes": 0,
            "aborted": 0,
            "window_episodes": 0,
            "success_rate": None,
            "mean_score": None,
        }
        summary = {
            "time": 5.0,
            "train": figures,
            "eval": figures,
            "env_steps": 0,
            "learner": {"alive": False},
        }
        dash.publish_summary(json.dumps(summary).encode(), summary)
        content_type, text = scrape(dash.port, OPENMETRICS)
        assert content_type.startswith("application/openmetrics-text; version=1.0.0")
        assert text.endswith("# EOF\n")
        got = samples(parse_openmetrics(text))
        assert value(got, "ncpdoom_updated_timestamp_seconds") == 5.0
        assert value(got, "ncpdoom_episodes_total", mode="train") == 0
        assert value(got, "ncpdoom_learner_alive") == 0
        assert not [k for k in got if k[0] in ("ncpdoom_success_ratio", "ncpdoom_score_mean")]  # unknown yet
        assert not [k for k in got if k[0] == "ncpdoom_learner_updates_total"]  # no stats yet
    finally:
        dash.close()


def test_prometheus_own_linter_finds_nothing_in_a_whole_summary() -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool is missing: apt-get install prometheus (Debian) to lint the names")
    metrics = run_metrics.RunMetrics(RUN, 10, start_time=1000.0)
    metrics.set_alive("actor", "a0", True, 1000.0)
    metrics.add_heartbeat(schema.Heartbeat("actor", "a0", env_steps=60, steps_per_s=30.0), 1001.0)
    metrics.add_episode(episode(1, "train", True, 20, 80.0), 1001.0)
    metrics.add_episode(episode(2, "train", False, 30, 60.0), 1001.0)  # two: a sample std
    stats = schema.LearnerStats(
        updates=3, loss=0.5, mean_q=0.1, policy_lag=1.0, replay_ratio=2.0, replay_ratio_target=4.0, holds=1,
        reject_reasons={"experience": 1},
    )  # fmt: skip
    metrics.add_stats(stats, 1001.0)
    summary = metrics.build_summary(1002.0, reject_reasons={"episode": 2}, drop_reasons={"oversize": 1})
    dash = Dashboard("127.0.0.1", 0, RUN, 0.1)
    assert dash.start()
    try:
        dash.publish_summary(json.dumps(summary).encode(), summary)
        _, text = scrape(dash.port, None)
    finally:
        dash.close()
    names = {name for name, _ in samples(parse_text(text))}
    assert {prometheus.exposed_name(n) for n in prometheus.METRICS} <= names  # every family has a sample
    lint = subprocess.run(
        [promtool, "check", "metrics"], input=text.encode(), capture_output=True, timeout=60
    )
    assert lint.returncode == 0, lint.stdout.decode() + lint.stderr.decode()


# ------------------------------------------------------------------------------------------ a live monitor


def episode(n: int, mode: schema.Mode, success: bool, steps: int, score: float) -> schema.EpisodeRecord:
    return schema.EpisodeRecord(
        actor="a0", episode=n, success=success, steps=steps, tics=4 * steps, score=score, policy_version=n,
        mode=mode, aborted=n == 3, time=time.time(),
    )  # fmt: skip


def same_summary(port: int) -> tuple[dict[str, Any], Samples, Samples, str]:
    """/summary.json and both scrapes of one summary: retried while a newer one came between them."""

    def attempt() -> tuple[dict[str, Any], Samples, Samples, str] | None:
        before = json.loads(get(port, "/summary.json")[2])
        content_type, text = scrape(port, None)
        om_type, om_text = scrape(port, OPENMETRICS)
        after = json.loads(get(port, "/summary.json")[2])
        if before["time"] != after["time"]:
            return None
        plain, om = samples(parse_text(text)), samples(parse_openmetrics(om_text))
        assert content_type.startswith("text/plain; version=0.0.4")
        assert om_type.startswith("application/openmetrics-text; version=1.0.0") and om_text.endswith(
            "# EOF\n"
        )
        return after, plain, om, om_text

    return wait_for(attempt, "a scrape between two reads of one summary", 30.0)


@pytest.mark.timeout(180)
def test_metrics_of_a_live_monitor_equal_its_summary(procs: Procs) -> None:
    endpoint = bus.free_tcp_endpoint()
    http_port = int(bus.free_tcp_endpoint().rsplit(":", 1)[1])
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    wait_port(endpoint)
    procs.start(
        "monitor", "-m", "services.monitor", "--connect", endpoint, "--run", RUN,
        "--http-port", str(http_port),
        "--set", "monitor.period_s=1.0", "--set", "monitor.print_period_s=0",
        "--set", "monitor.stale_after_s=120",  # the actor and learner beat once: alive throughout
    )  # fmt: skip
    wait_port(f"tcp/127.0.0.1:{http_port}")
    oversize = limits.kind_limits(load_config())["episode"] + 1

    with bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=10)) as session:
        # The monitor declares its token after its subscribers: once this session sees the token, what
        # it publishes reaches them.
        def monitor_token() -> bool | None:
            replies = session.liveliness().get(keys.alive_role(RUN, "monitor"), timeout=2.0)
            return any(r.ok is not None for r in replies) or None

        procs.wait_alive(monitor_token, "the monitor's liveliness token", 30.0)
        tokens = [
            session.liveliness().declare_token(keys.alive(RUN, role, id))
            for role, id in (("actor", "a0"), ("learner", "l0"))
        ]
        beat = schema.Heartbeat("actor", "a0", env_steps=900, steps_per_s=120.0, buffered=3, dropped=2)
        session.put(keys.heartbeat(RUN, "actor", "a0"), codec.encode_heartbeat(beat))
        learner_beat = schema.Heartbeat("learner", "l0", env_steps=900)
        session.put(keys.heartbeat(RUN, "learner", "l0"), codec.encode_heartbeat(learner_beat))
        episodes = bus.json_publisher(session, keys.episode(RUN, "a0"), block=True)
        sent = [
            episode(0, "train", True, 20, 80.0),
            episode(1, "train", False, 75, -300.0),
            episode(2, "train", True, 30, 60.0),
            episode(3, "train", False, 10, -50.0),  # aborted
            episode(4, "eval", True, 15, 90.0),
            episode(5, "eval", False, 25, 70.0),
        ]
        for rec in sent:
            episodes.put(codec.encode_episode(rec))
        episodes.put(b"{not json")  # malformed: refused by the monitor, reason "episode"
        episodes.put(b"x" * oversize)  # over the episode limit: dropped unread, reason "oversize"
        stats = schema.LearnerStats(
            updates=340, updates_per_s=12.5, samples_per_s=1600.0, env_steps=880, loss=0.04, mean_q=1.5,
            replay_size=640, policy_version=34, policy_lag=2.5, rejected_messages=5, dropped_messages=7,
            replay_ratio=3.75, replay_ratio_target=4.0, actors_held=True, held_share=0.25, holds=9,
            reject_reasons={"experience": 2, "experience reward": 3}, dropped_oversize=4,
        )  # fmt: skip
        session.put(keys.stats(RUN), codec.encode_stats(stats))

        def everything_counted() -> dict[str, Any] | None:
            status, _, body = get(http_port, "/summary.json")
            s = json.loads(body) if status == 200 else None
            counted = s is not None and (
                s["train"]["episodes"], s["eval"]["episodes"], s["learner"]["updates"],
                s["monitor"]["rejected_messages"], s["monitor"]["drop_reasons"].get("oversize"),
                s["actors_alive"], s["learner"]["alive"],
            ) == (3, 2, 340, 1, 1, 1, True)  # fmt: skip
            return s if counted else None

        procs.wait_alive(everything_counted, "a summary with every message counted", 30.0)
        s, plain, om, om_text = same_summary(http_port)
        for token in tokens:
            token.undeclare()

    # Both formats tell the same samples (OpenMetrics adds only the counters' `_created`, here none).
    assert plain == om
    got = om
    assert value(got, "ncpdoom_updated_timestamp_seconds") == s["time"]
    assert value(got, "ncpdoom_run_info", scenario="basic") == 1
    assert (
        "# TYPE ncpdoom_actor_state stateset" in om_text and "# UNIT ncpdoom_success_ratio ratio" in om_text
    )

    # The episode figures, per mode: what the summary says, and what was sent.
    for mode in ("train", "eval"):
        m = s[mode]
        assert value(got, "ncpdoom_episodes_total", mode=mode) == m["episodes"]
        assert value(got, "ncpdoom_episodes_aborted_total", mode=mode) == m["aborted"]
        assert value(got, "ncpdoom_window_episodes", mode=mode) == m["window_episodes"]
        assert value(got, "ncpdoom_success_ratio", mode=mode) == m["success_rate"]
        assert value(got, "ncpdoom_score_mean", mode=mode) == m["mean_score"]
        assert value(got, "ncpdoom_score_std", mode=mode) == m["std_score"]
        assert value(got, "ncpdoom_episode_steps_mean", mode=mode) == m["mean_steps"]
    assert value(got, "ncpdoom_success_ratio", mode="train") == pytest.approx(2 / 3)
    assert value(got, "ncpdoom_score_mean", mode="eval") == 80.0
    assert value(got, "ncpdoom_episode_steps_mean", mode="eval") == 20.0
    assert value(got, "ncpdoom_episodes_aborted_total", mode="train") == 1

    # Steps and who is alive.
    assert value(got, "ncpdoom_env_steps_total") == s["env_steps"] == 900
    assert value(got, "ncpdoom_env_steps_per_second") == s["env_steps_per_s"] == 120.0
    assert value(got, "ncpdoom_actors_alive") == s["actors_alive"] == 1
    assert by_label(got, "ncpdoom_processes_alive", "role") == s["alive"]
    assert s["alive"]["learner"] == 1 and value(got, "ncpdoom_learner_alive") == 1
    a0 = s["actors"]["a0"]
    assert by_label(got, "ncpdoom_actor_state", "ncpdoom_actor_state", actor="a0") == {
        "alive": 1, "hung": 0, "gone": 0
    }  # fmt: skip
    assert value(got, "ncpdoom_actor_episodes_total", actor="a0") == a0["episodes"] == len(sent)
    assert value(got, "ncpdoom_actor_env_steps_total", actor="a0") == a0["env_steps"]
    assert value(got, "ncpdoom_actor_env_steps_per_second", actor="a0") == a0["steps_per_s"]
    assert value(got, "ncpdoom_actor_buffered_sequences", actor="a0") == a0["buffered_sequences"] == 3
    assert value(got, "ncpdoom_actor_dropped_sequences_total", actor="a0") == a0["dropped_sequences"] == 2
    assert value(got, "ncpdoom_actor_held", actor="a0") == a0["held"]

    # The learner, with the replay-ratio limiter's figures.
    ln = s["learner"]
    for name, field, sent_value in (
        ("ncpdoom_learner_updates_total", "updates", 340),
        ("ncpdoom_learner_updates_per_second", "updates_per_s", 12.5),
        ("ncpdoom_learner_samples_per_second", "samples_per_s", 1600.0),
        ("ncpdoom_learner_policy_version", "policy_version", 34),
        ("ncpdoom_learner_loss", "loss", 0.04),
        ("ncpdoom_learner_mean_q", "mean_q", 1.5),
        ("ncpdoom_learner_replay_sequences", "replay_size", 640),
        ("ncpdoom_learner_replay_ratio", "replay_ratio", 3.75),
        ("ncpdoom_learner_replay_ratio_target", "replay_ratio_target", 4.0),
        ("ncpdoom_learner_actors_held", "actors_held", True),
        ("ncpdoom_learner_held_ratio", "held_share", 0.25),
        ("ncpdoom_learner_holds_total", "holds", 9),
    ):
        assert value(got, name) == ln[field] == sent_value, name
    assert value(got, "ncpdoom_policy_lag") == s["policy_lag"] == 2.5

    # Refused and dropped, by role and by reason: they add up to the summary's totals.
    rejected = by_label(got, "ncpdoom_rejected_messages_total", "role")
    assert rejected == s["rejected_by_role"] and math.fsum(rejected.values()) == s["rejected_messages"]
    assert rejected["monitor"] == 1 and rejected["learner"] == 5
    assert by_label(got, "ncpdoom_rejected_by_reason_total", "reason", role="monitor") == {"episode": 1}
    assert by_label(got, "ncpdoom_rejected_by_reason_total", "reason", role="learner") == ln["reject_reasons"]
    monitor_drops = by_label(got, "ncpdoom_dropped_messages_total", "reason", role="monitor")
    assert monitor_drops == s["monitor"]["drop_reasons"] and monitor_drops["oversize"] == 1
    learner_drops = by_label(got, "ncpdoom_dropped_messages_total", "reason", role="learner")
    assert learner_drops == {"oversize": 4, "queue full": 3}
    assert math.fsum(monitor_drops.values()) + math.fsum(learner_drops.values()) == s["dropped_messages"]
