"""A flood of large messages on a real learner and a real monitor behind a real router: memory stays
bounded by the configured byte limits, every drop is counted by reason, and the learner trains on.

A router, a learner and a monitor run as their own processes over loopback. This process feeds the
learner valid experience (one sequence a message) so that it trains, then, paced, sends:

* to the learner's experience keys: junk payloads just under the experience decoder's limit (queued,
  then refused by the decoder, or dropped when the queue is full), payloads over it (dropped unread in
  the callback) and a few over the session's maximum message size (dropped by the router);
* to the monitor's episode keys: junk just under the JSON decoders' 1 MiB limit, payloads over it, and
  a few over the session's limit.

The resident memory of both processes (``VmRSS`` of /proc/PID/status) is sampled throughout and must
stay under a bound computed from the configured byte limits plus a baseline measured before the flood,
with a wide margin. Then: every oversized payload the router let through is counted as ``oversize``
exactly (so the ones over the session limit never arrived), every junk message is either refused or
dropped as ``queue full``, and the learner published stats with rising updates during the flood.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from badwire import Geometry, Wire
from processes import Collector, routed_client

from common.config import load_config
from common.wire import codec, keys, limits, schema
from services import bus

RUN = "bytes"
MIB = 2**20
SETTINGS: dict[str, dict[str, Any]] = {
    "model": {"name": "gru"},
    "replay": {"seq_len": 6, "burn_in": 2, "min_size": 8, "capacity": 4000},
    "learn": {
        "batch_size": 4,
        "replay_ratio": 8.0,
        "publish_every": 5,
        "checkpoint_every_s": 600,
        "max_policy_lag": 0,
        "rate_limit": False,
    },
    "monitor": {"period_s": 0.5, "print_period_s": 0, "tensorboard": False, "http_port": 0},
    "net": {"run": RUN, "connect_timeout_s": 30},
}
JUNK_LEARNER = 60  # junk experience messages just under the decoder's limit (13 MB each)
JUNK_MONITOR = 300  # junk episode messages just under 1 MiB
VALID = 80  # valid experience messages, one sequence each, interleaved


def rss(pid: int) -> int:
    """Resident memory of ``pid`` in bytes (VmRSS), 0 once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    line = next(x for x in status.splitlines() if x.startswith("VmRSS:"))
    return int(line.split()[1]) * 1024


class Sampler(threading.Thread):
    """Samples the RSS of some processes every 50 ms until stopped; keeps the peak of each."""

    def __init__(self, pids: dict[str, int]) -> None:
        super().__init__(daemon=True)
        self.pids = pids
        self.peak = dict.fromkeys(pids, 0)
        self.samples = 0
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            for name, pid in self.pids.items():
                self.peak[name] = max(self.peak[name], rss(pid))
            self.samples += 1
            self.halt.wait(0.05)

    def stop(self) -> dict[str, int]:
        self.halt.set()
        self.join()
        return self.peak


def junk(size: int, i: int, base: bytes) -> bytes:
    """``size`` bytes no decoder accepts, each one different (a msgpack/JSON-invalid first byte)."""
    head = b"\xc1" + i.to_bytes(8, "little")  # 0xc1 is never used in msgpack, and is not JSON either
    return head + base[: size - len(head)]


@pytest.mark.timeout(420)
def test_a_flood_of_large_messages_keeps_memory_bounded_and_every_drop_is_counted(tmp_path: Path) -> None:
    from common.agent.models import build_model

    cfg = load_config(
        overrides=[f"{s}.{k}={json.dumps(v)}" for s, d in SETTINGS.items() for k, v in d.items()], environ={}
    )
    state_size = build_model(cfg.model, cfg.env.frame_size).state_size
    bounds = limits.kind_limits(cfg, state_size)
    exp_limit, json_limit = bounds["experience"], bounds["episode"]
    session_limit = limits.session_max_message_bytes(cfg)
    queue_bytes = limits.ingest_queue_bytes(cfg, state_size)
    geom = Geometry(
        seq_len=cfg.replay.seq_len, frame_size=cfg.env.frame_size, state_size=state_size, model="gru"
    )
    w = Wire(geom, actor="feeder")
    rng = np.random.default_rng(3)
    base = os.urandom(max(exp_limit, json_limit) + 64)

    figures: dict[str, Any] = {}
    # The test's client accepts anything: what is refused is refused by the router and the services.
    with routed_client(tmp_path, RUN, max_message_bytes=2**30) as (procs, endpoint, session):
        stats = Collector(codec.decode_stats)
        summaries = Collector(codec.decode_summary)
        subs = [
            session.declare_subscriber(keys.stats(RUN), stats),
            session.declare_subscriber(keys.summary(RUN), summaries),
        ]
        sets = [
            a
            for s, d in SETTINGS.items()
            for k, v in d.items()
            for a in ("--set", f"{s}.{k}={json.dumps(v)}")
        ]
        common = ["--connect", endpoint, *sets]
        learner = procs.start(
            "learner", "-m", "services.learner", *common, "--run-dir", str(tmp_path / "run")
        )
        monitor = procs.start("monitor", "-m", "services.monitor", *common, "--id", "monitor")

        def wait(probe: Any, what: str, timeout: float = 120.0) -> Any:
            return procs.wait_alive(probe, what, timeout)

        feed = bus.bulk_publisher(session, keys.experience(RUN, "feeder"))
        sent_valid = 0

        def send_valid() -> None:
            nonlocal sent_valid
            seq = dataclasses.replace(w.sequence(rng), policy_version=0)
            feed.put(codec.encode_experience("feeder", [seq], cfg.env.scenario))
            sent_valid += 1

        wait(lambda: stats.latest(), "the learner's stats")
        for _ in range(20):
            send_valid()
        wait(lambda: (s := stats.latest()) and s.updates >= 5 and s, "the learner training")
        wait(lambda: summaries.latest(), "a summary")
        # The baseline: the peak over a few seconds of training before the flood.
        pids = {"learner": learner.pid, "monitor": monitor.pid}
        sampler = Sampler(pids)
        sampler.start()
        for _ in range(6):
            send_valid()
            time.sleep(0.5)
        baseline = sampler.stop()

        learner_pubs = [bus.bulk_publisher(session, keys.experience(RUN, f"flood-{i}")) for i in range(4)]
        monitor_pubs = [bus.bulk_publisher(session, keys.episode(RUN, f"flood-{i}")) for i in range(4)]
        over_learner = [exp_limit + 1, exp_limit + MIB, 40 * MIB]  # under the session limit: to the learner
        over_monitor = [json_limit + 1, 8 * MIB, 40 * MIB]
        over_session = session_limit + MIB  # the router drops these
        sent = {"learner junk": 0, "learner oversize": 0, "monitor junk": 0, "monitor oversize": 0}
        sampler = Sampler(pids)
        sampler.start()
        t0 = time.monotonic()
        u0 = stats.require_latest("learner stats").updates
        stats_before = len(stats.values())
        for i in range(JUNK_MONITOR):
            if i % (JUNK_MONITOR // JUNK_LEARNER) == 0:
                learner_pubs[i % 4].put(junk(exp_limit - int(rng.integers(0, 1024)), i, base))
                sent["learner junk"] += 1
            monitor_pubs[i % 4].put(junk(json_limit - int(rng.integers(0, 1024)), i, base))
            sent["monitor junk"] += 1
            if i % 20 == 0:
                size = over_learner[(i // 20) % 3]
                learner_pubs[0].put(junk(size, i, base) if size <= len(base) else bytes(size))
                sent["learner oversize"] += 1
                size = over_monitor[(i // 20) % 3]
                monitor_pubs[0].put(junk(size, i, base) if size <= len(base) else bytes(size))
                sent["monitor oversize"] += 1
            if i % 100 == 50:
                learner_pubs[1].put(bytes(over_session))
                monitor_pubs[1].put(bytes(over_session))
            if i % 4 == 0 and sent_valid < VALID:
                send_valid()
            time.sleep(0.03)
        flood_s = time.monotonic() - t0
        procs.assert_alive()

        def counted() -> tuple[schema.LearnerStats, dict[str, Any]] | None:
            st, s = stats.require_latest("learner stats"), summaries.require_latest("summary")
            m = s["monitor"]
            done = (
                st.dropped_oversize == sent["learner oversize"]
                and st.rejected_messages + (st.dropped_messages - st.dropped_oversize) + st.replay_size
                == sent["learner junk"] + sent_valid
                and m["drop_reasons"].get("oversize") == sent["monitor oversize"]
                and m["reject_reasons"].get("episode", 0) + m["drop_reasons"].get("queue full", 0)
                >= sent["monitor junk"]
                # the monitor's copy of the learner's figures is a stats message behind at times
                and s["learner"]["dropped_oversize"] == st.dropped_oversize
            )
            return (st, s) if done else None

        try:
            st, s = wait(counted, "every message refused or counted as dropped", 120)
        except AssertionError:
            st, s = stats.require_latest("learner stats"), summaries.require_latest("summary")
            raise AssertionError(
                f"sent {sent}, valid {sent_valid}; learner {st}; monitor {s['monitor']}"
            ) from None
        peak = sampler.stop()
        during = [x for x in stats.values()[stats_before:] if x.updates > u0]
        figures = {
            "sent": sent,
            "valid_sent": sent_valid,
            "flood_seconds": round(flood_s, 1),
            "learner": {
                "rejected": st.rejected_messages,
                "dropped": st.dropped_messages,
                "dropped_oversize": st.dropped_oversize,
                "replay_size": st.replay_size,
                "updates_before": u0,
                "updates_after": st.updates,
            },
            "monitor": s["monitor"],
            "baseline_rss_mib": {k: round(v / MIB, 1) for k, v in baseline.items()},
            "peak_rss_mib": {k: round(v / MIB, 1) for k, v in peak.items()},
            "rss_samples": sampler.samples,
            "limits_mib": {
                "learner_queue": round(queue_bytes / MIB, 1),
                "experience_message": round(exp_limit / MIB, 2),
                "monitor_inbox": round(cfg.monitor.inbox_bytes / MIB, 1),
                "session": round(session_limit / MIB, 1),
            },
        }
        print("flood-bytes-figures:", json.dumps(figures, indent=1))
        # Memory: the baseline plus what the queues may hold, plus a few messages being reassembled or
        # decoded at once (the largest one that reaches each process: 40 MiB), plus a wide margin.
        in_flight = 3 * 40 * MIB
        learner_bound = baseline["learner"] * 1.3 + queue_bytes + 4 * exp_limit + in_flight + 100 * MIB
        monitor_bound = baseline["monitor"] * 1.3 + cfg.monitor.inbox_bytes + in_flight + 100 * MIB
        assert peak["learner"] <= learner_bound, figures
        assert peak["monitor"] <= monitor_bound, figures
        assert sampler.samples >= 10 * flood_s  # sampled throughout
        # The learner trained and published stats all through the flood.
        assert len(during) >= flood_s / 2, figures
        assert during[-1].updates > during[0].updates, figures
        assert s["learner"]["dropped_oversize"] == st.dropped_oversize
        for p in (*learner_pubs, *monitor_pubs, feed):
            p.undeclare()
        for sub in subs:
            sub.undeclare()
        for name in ("monitor", "learner", "router"):
            assert procs.stop(name) == 0, procs.log(name)
    if out := os.environ.get("NCPDOOM_FLOOD_BYTES_FIGURES"):
        Path(out).write_text(json.dumps(figures, indent=2) + "\n")
