"""The distributed service as real processes over real Zenoh on loopback.

The tests of :class:`TestCluster` share one small cluster (a router, the learner, two actors and the
monitor, each its own ``python -m services.<role>`` process on a free port) and watch it from a client
session in this process: learner stats, episodes, heartbeats and summaries, as any other Zenoh client
would. They run in file order: the flow checks first, then the actors are stopped (the summary and
late-joiner checks need a quiet run). The ``up`` tests run ``ncpdoom up`` itself, as a subprocess.
Everything is made cheap (one environment per actor, 30-step episodes, tiny replay and batches) and
every process a test starts is stopped, with whatever it spawned, and checked gone with psutil.
"""

from __future__ import annotations

import itertools
import json
import re
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from helpers import Feeds, UpProcess, cheap, ending, set_args
from processes import (
    Collector,
    Procs,
    assert_all_gone,
    client,
    command_lines,
    routed_client,
    stop_tree,
    tree,
    wait_for,
)

from common.learning.checkpoint import load_checkpoint
from common.metrics.run_metrics import RunMetrics
from common.wire import codec, keys, schema
from common.wire.schema import Summary
from services import bus

RUN = "svctest"

# Cheap settings shared by the cluster and the `up` runs (tests/helpers.py's CHEAP).
CHEAP = cheap(RUN, net={"heartbeat_period_s": 0.25})  # default 1 s


# ----------------------------------------------------------------------------------------- the cluster


@dataclass
class Cluster(Feeds):
    procs: Procs
    endpoint: str
    run_dir: Path
    session: zenoh.Session
    actors: list[str] = field(default_factory=lambda: ["actor-0", "actor-1"])

    def __post_init__(self) -> None:
        Feeds.__init__(self)

    def start(self, role: str, name: str, *extra: str) -> subprocess.Popen:
        args = ["-m", f"services.{role}", "--connect", self.endpoint, *set_args(CHEAP), *extra]
        return self.procs.start(name, *args)

    def start_actor(self, name: str, index: int = 0, num_actors: int = 1) -> subprocess.Popen:
        return self.start("actor", name, "--id", name, "--index", str(index), "--num-actors", str(num_actors))

    def wait(self, probe: Any, what: str, timeout: float = 60.0) -> Any:
        self.check_alive()
        return wait_for(probe, what, timeout, self.procs.logs)

    def check_alive(self) -> None:
        """The router, learner and monitor run (actors come and go)."""
        codes = {n: p.poll() for n, p in self.procs.procs.items() if n in ("router", "learner", "monitor")}
        dead = {n: code for n, code in codes.items() if code is not None}
        assert not dead, f"died: {dead}\n{self.procs.logs()}"

    def stop_actors(self) -> None:
        """SIGTERM the cluster's actors (idempotent); each must exit 0."""
        for name in self.actors:
            proc = self.procs.procs[name]
            if proc.poll() is None:
                assert self.procs.stop(name) == 0, self.procs.log(name)
            assert proc.returncode == 0, self.procs.log(name)

    def episodes_of(self, actor: str) -> list[schema.EpisodeRecord]:
        return [e for e in self.episodes.values() if e.actor == actor]


@pytest.fixture(scope="class")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    base = tmp_path_factory.mktemp("cluster")
    with routed_client(base, RUN) as (procs, endpoint, session):
        c = Cluster(procs, endpoint, base / "run", session)
        c.subscribe(session, RUN)  # before anything publishes: the test sees every episode the monitor sees
        c.start("monitor", "monitor", "--run-dir", str(c.run_dir))
        c.wait(c.summary, "the monitor's first summary")
        c.start("learner", "learner", "--run-dir", str(c.run_dir))
        c.wait(c.stats.latest, "the learner's first stats")
        for i, name in enumerate(c.actors):
            c.start_actor(name, i, len(c.actors))
        yield c


@pytest.mark.timeout(300)
class TestCluster:
    """One cluster for these checks, run in this order (the last three stop the cluster's actors); each
    can also run on its own (``-k``)."""

    def test_experience_flows_from_the_actors_to_the_learner(self, cluster: Cluster) -> None:
        c = cluster
        first = c.wait(
            lambda: (s := c.stats.latest()) is not None and s.env_steps > 0 and s, "experience at the learner"
        )
        last = c.wait(
            lambda: (
                (s := c.stats.require_latest("learner stats")).updates > 0
                and s.env_steps > first.env_steps
                and s.replay_size > first.replay_size
                and s
            ),
            "env_steps and replay_size rising, and updates",
        )
        assert last.loss is not None and last.mean_q is not None and last.policy_lag is not None
        assert last.rejected_messages == 0 and last.dropped_messages == 0
        seq = c.stats.values()
        for a, b in itertools.pairwise(seq):  # counters never go backwards
            assert b.env_steps >= a.env_steps and b.replay_size >= a.replay_size and b.updates >= a.updates

    def test_every_process_beats_at_the_configured_period(self, cluster: Cluster) -> None:
        c = cluster
        period = CHEAP["net"]["heartbeat_period_s"]

        def times() -> dict[str, list[float]] | None:
            by_process: dict[str, list[float]] = {p: [] for p in ("learner", "monitor", *c.actors)}
            for b in c.beats.values():  # one learner and one monitor, actors by id
                by_process.setdefault(b.id if b.role == "actor" else b.role, []).append(b.time)
            return by_process if all(len(t) >= 8 for t in by_process.values()) else None

        for process, stamps in c.wait(times, "eight heartbeats from every process").items():
            gap = statistics.median(b - a for a, b in itertools.pairwise(stamps))
            assert period * 0.9 <= gap <= period * 1.5, f"{process} beats every {gap:.2f} s, not {period} s"

    def test_weight_versions_advance_and_the_actors_act_with_them(self, cluster: Cluster) -> None:
        c = cluster

        def rising() -> bool:
            for actor in c.actors:
                versions = [e.policy_version for e in c.episodes_of(actor)]
                if len(versions) < 2 or versions[-1] <= versions[0] or versions[-1] < 3:
                    return False
            return True

        c.wait(rising, "episodes of every actor played by ever newer weights", timeout=90)
        played = max(e.policy_version for e in c.episodes.values())
        c.wait(
            lambda: c.stats.require_latest("learner stats").policy_version >= played,
            "the learner's stats to show that version",
        )
        for actor in c.actors:
            versions = [e.policy_version for e in c.episodes_of(actor)]
            assert versions == sorted(versions), f"{actor} went back to older weights: {versions}"

            def beats(actor: str = actor) -> list[int]:
                return [b.policy_version for b in c.beats.values() if b.role == "actor" and b.id == actor]

            # Heartbeats come once a second: on a fast machine the episodes can rise within one.
            c.wait(
                lambda: len(b := beats()) >= 2 and b[-1] > b[0], f"{actor}'s heartbeats to show newer weights"
            )
            assert beats() == sorted(beats()), f"{actor}'s heartbeats went back to older weights"
        versions = [s.policy_version for s in c.stats.values()]
        assert versions == sorted(versions) and versions[-1] > versions[0]

    def test_the_summary_agrees_with_the_episodes_sent(self, cluster: Cluster) -> None:
        c = cluster
        c.wait(lambda: len(c.episodes.values()) >= 4, "a few episodes")
        c.stop_actors()  # the episode stream ends: the monitor's figures can be compared with ours

        def counted() -> tuple[dict[str, Any], list[Any]] | None:
            # An actor's last episode can still be on its way to us (or to the monitor) when it has
            # exited, so both sides are read again until they agree.
            s, sent = c.summaries.require_latest("summary"), c.episodes.values()
            done = sum(s[m]["episodes"] + s[m]["aborted"] for m in ("train", "eval"))
            gone = all(s["actors"].get(a, {}).get("state") == "gone" for a in c.actors)
            return (s, sent) if done == len(sent) and gone and s["time"] > time.time() - 2 else None

        s, sent = c.wait(counted, "a summary counting every episode sent, with every actor gone")
        assert not c.episodes.errors
        by_mode = {m: [e for e in sent if e.mode == m and not e.aborted] for m in ("train", "eval")}
        for mode, eps in by_mode.items():
            fig = s[mode]
            assert fig["episodes"] == fig["window_episodes"] == len(eps), mode
            if not eps:
                assert fig["mean_score"] is None
                continue
            n = len(eps)
            assert fig["success_rate"] == pytest.approx(sum(e.success for e in eps) / n)
            assert fig["mean_steps"] == pytest.approx(sum(e.steps for e in eps) / n)
            assert fig["mean_tics"] == pytest.approx(sum(e.tics for e in eps) / n)
            assert fig["mean_score"] == pytest.approx(sum(e.score for e in eps) / n)
            assert fig["min_policy_version"] == min(e.policy_version for e in eps)
            assert fig["max_policy_version"] == max(e.policy_version for e in eps)
        assert by_mode["train"], "no training episode at all"
        for actor in c.actors:
            assert s["actors"][actor]["episodes"] == len(c.episodes_of(actor))
            assert s["actors"][actor]["state"] == "gone"
        assert s["actors_alive"] == 0 and s["alive"]["learner"] == 1 and s["alive"]["monitor"] == 1
        assert s["env_steps"] >= sum(e.steps for e in sent)
        assert s["rejected_messages"] == 0 and s["dropped_messages"] == 0

        # The learner counted every step once: at least the finished episodes' steps (their every window
        # arrived), at most what the actors stepped (the burn-in overlap of consecutive windows subtracted).
        stepped = 0
        for actor in c.actors:
            m = re.search(r"stopped after (\d+) steps", c.procs.log(actor))
            assert m, c.procs.log(actor)
            stepped += int(m.group(1))
        finished = sum(e.steps for e in sent if not e.aborted)
        learner = c.wait(
            lambda: (st := c.stats.require_latest("learner stats")).env_steps >= finished and st,
            "the learner to ingest all",
        )
        assert finished <= learner.env_steps <= stepped
        lab = c.wait(
            lambda: (
                (x := c.summaries.require_latest("summary"))["learner"]["updates"]
                == c.stats.require_latest("learner stats").updates
                and x
            ),
            "the learner's figures in the summary",
        )
        assert lab["learner"]["policy_version"] == c.stats.require_latest("learner stats").policy_version

        on_disk = json.loads((c.run_dir / "summary.json").read_text())
        assert on_disk["train"]["episodes"] == len(by_mode["train"]) and on_disk["run"] == RUN
        rows = (c.run_dir / "episodes.csv").read_text().splitlines()
        assert len(rows) == 1 + len(sent)

    def test_a_late_actor_gets_the_current_weights_at_once(self, cluster: Cluster) -> None:
        c = cluster
        c.wait(  # when run on its own
            lambda: c.stats.require_latest("learner stats").policy_version >= 3, "some training"
        )
        c.stop_actors()  # no experience: the learner catches up with its replay ratio and stops updating

        def settled() -> schema.LearnerStats | None:
            recent = [s for s in c.stats.values() if s.time > time.time() - 2.5]
            if len(recent) < 2 or recent[0].updates != recent[-1].updates:
                return None
            return recent[-1] if recent[-1].policy_version == recent[0].policy_version else None

        version = c.wait(settled, "the learner idle").policy_version
        assert version >= 2, "the learner never published trained weights"
        c.start_actor("late")
        beat = c.wait(
            lambda: next((b for b in c.beats.values() if b.role == "actor" and b.id == "late"), None),
            "the late actor's first heartbeat",
        )
        assert beat.policy_version == version  # from the learner's queryable: nothing was published since
        assert f"started with weights version {version}" in c.procs.log("late")
        first = c.wait(lambda: next(iter(c.episodes_of("late")), None), "the late actor's first episode")
        assert first.policy_version >= version
        assert c.procs.stop("late") == 0

    def test_a_killed_actor_leaves_actors_alive_at_once(self, cluster: Cluster) -> None:
        c = cluster
        victim = c.start_actor("victim")

        def alive(s: dict[str, Any]) -> bool:
            return s["actors"].get("victim", {}).get("state") == "alive"

        s = c.wait(lambda: (x := c.summary()) and alive(x) and x, "the victim alive in the summary")
        before = s["actors_alive"]
        engines = tree(victim.pid)[1:]
        assert engines, "the actor runs no engine process"
        victim.kill()  # SIGKILL: no goodbye, its liveliness token goes with its connection
        victim.wait()
        killed = time.time()
        s = wait_for(
            lambda: (
                x if (x := c.summaries.require_latest("summary"))["time"] > killed and not alive(x) else None
            ),
            "the victim gone",
            timeout=8,
        )
        assert s["actors_alive"] == before - 1 and s["actors"]["victim"]["state"] == "gone"
        assert time.time() - killed < 8
        stop_tree(victim)  # its orphaned engine goes with its process group
        assert_all_gone(engines)


# -------------------------------------------------------------------------------------------- `ncpdoom up`


class Up(UpProcess):
    """``ncpdoom up`` runs on one run directory, each with its own router port."""

    def start(self, *extra: str, actors: int = 2) -> subprocess.Popen:
        self.endpoint = bus.free_tcp_endpoint()
        return self.launch("--actors", str(actors), "--print-every", "1", *extra, *set_args(CHEAP))


@pytest.fixture
def upr(tmp_path: Path) -> Iterator[Up]:
    yield from ending(Up(tmp_path), Up.close)


def checkpoint_counters(run_dir: Path) -> dict[str, Any]:
    return dict(load_checkpoint(run_dir / "checkpoints" / "latest.pt")["counters"])


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_up_stops_cleanly_on_sigint_and_on_its_own_and_resumes(upr: Up) -> None:
    run_dir = upr.run_dir
    # 1: train a little, then Ctrl-C.
    upr.start("--max-minutes", "5")
    with client(upr.endpoint, RUN) as session:
        stats = Collector(codec.decode_stats)
        sub = session.declare_subscriber(keys.stats(RUN), stats)
        upr.wait(
            lambda: (s := stats.latest()) is not None and s.updates >= 4 and s.policy_version >= 3,
            "some training under `up`",
        )
        upr.wait(lambda: (run_dir / "summary.json").is_file(), "summary.json")
        names = command_lines(upr.snapshot())
        for service in ("services.router", "services.learner", "services.monitor", "vizdoom"):
            assert service in names, names
        assert names.count("services.actor") == 2, names
        assert upr.proc is not None
        upr.proc.send_signal(signal.SIGINT)  # what Ctrl-C sends (the children are in their own groups)
        assert upr.finish(60) == 0, upr.logs()
        last = stats.require_latest("learner stats")
        sub.undeclare()
    assert "ncpdoom up: stopped after" in upr.output()
    upr.assert_clean()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["learner"]["updates"] is not None and summary["train"]["episodes"] >= 1
    rows = len((run_dir / "episodes.csv").read_text().splitlines()) - 1
    assert rows >= 1
    counters = checkpoint_counters(run_dir)
    updates, version = counters["updates"], counters["policy_version"]
    assert updates >= last.updates and version >= last.policy_version >= 3

    # 2: the same run directory resumes, and `up` ends on its own (--max-minutes).
    upr.start("--max-minutes", "0.5")
    with client(upr.endpoint, RUN) as session:
        stats = Collector(codec.decode_stats)
        sub = session.declare_subscriber(keys.stats(RUN), stats)
        upr.wait(stats.latest, "stats from the resumed learner")
        assert upr.finish(90) == 0, upr.logs()
        sub.undeclare()
    assert "--max-minutes 0.5 reached" in upr.output(), upr.logs()
    upr.assert_clean()
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert f"{updates} updates, policy version {version}" in learner_log, learner_log
    resumed = stats.values()
    assert resumed[0].updates >= updates and resumed[0].policy_version > version  # published at start
    assert resumed[0].env_steps >= counters["env_steps"]
    for a, b in itertools.pairwise(resumed):
        assert b.updates >= a.updates and b.policy_version >= a.policy_version
    after = checkpoint_counters(run_dir)
    assert after["updates"] >= resumed[-1].updates
    assert after["policy_version"] >= resumed[-1].policy_version
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["monitor"]["restored_episodes"] == rows


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_up_fails_when_a_service_keeps_dying(upr: Up) -> None:
    damaged = upr.run_dir / "checkpoints" / "latest.pt"
    damaged.parent.mkdir(parents=True)
    damaged.write_bytes(b"not a checkpoint")  # the learner refuses to start over a damaged run
    upr.start("--max-minutes", "3", "--restarts", "1", actors=1)
    assert upr.finish(120) == 1, upr.logs()
    out = upr.output()
    assert "FAILED: learner exited" in out and "restarted 1 times" in out, upr.logs()
    assert (upr.run_dir / "logs" / "learner.log").read_text().count("no loadable checkpoint") >= 2
    upr.assert_clean()
    assert damaged.read_bytes() == b"not a checkpoint"  # left for a person to look at


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_up_replaces_a_killed_actor_and_dies_with_its_services(upr: Up) -> None:
    upr.start("--max-minutes", "3", actors=1)
    summary = upr.run_dir / "summary.json"

    def running() -> bool:
        if not summary.is_file():
            return False
        s = json.loads(summary.read_text())
        return bool(s) and s["actors_alive"] == 1 and s["learner"]["updates"] is not None

    upr.wait(running, "the actor and the learner running")
    assert upr.proc is not None
    actor = next(p for p in tree(upr.proc.pid) if "services.actor" in " ".join(p.cmdline()))
    engines = actor.children(recursive=True)
    assert engines, "the actor runs no engine"
    actor.kill()  # SIGKILL: its engine is orphaned; `up` reaps it and starts a new actor
    upr.wait(lambda: "actor-0 exited with -9: restart 1 of 3" in upr.output(), "`up` to restart the actor")
    assert_all_gone([actor, *engines])
    actor_log = upr.run_dir / "logs" / "actor-0.log"
    started = re.compile(r"actor-0: (started with weights|no learner answered)")  # past its session opening
    upr.wait(lambda: len(started.findall(actor_log.read_text())) == 2, "the new actor acting")

    upr.proc.kill()  # SIGKILL: `up` cleans nothing up; PR_SET_PDEATHSIG stops each child
    upr.proc.wait()
    upr.assert_clean(grace_s=30)
    assert "checkpoint" in (upr.run_dir / "logs" / "learner.log").read_text()  # it stopped cleanly


# ---------------------------------------------------------------------------------- without processes


def test_up_stops_on_a_full_evaluation_window_at_the_score(tmp_path: Path) -> None:
    from services.up import reached, read_summary

    def summary(full: bool, score: float | None) -> Summary:
        built = RunMetrics("r").summary(time.time())
        return msgspec.structs.replace(
            built, eval=msgspec.structs.replace(built.eval, window_full=full, mean_score=score)
        )

    assert reached(summary(True, 0.0), 0.0) and reached(summary(True, 71.5), 70.0)
    assert not reached(summary(False, 90.0), 70.0) and not reached(summary(True, 69.9), 70.0)
    assert not reached(summary(True, None), -1e12) and not reached(None, 70.0)
    assert not reached(summary(True, 90.0), None)
    path = tmp_path / "summary.json"
    path.write_bytes(codec.encode_summary(msgspec.to_builtins(summary(True, 90.0))))
    got = read_summary(path)
    assert got is not None and got.eval.mean_score == 90.0 and reached(got, 70.0)
    path.write_text(json.dumps({"v": 1, "kind": "summary", "time": time.time()}))
    assert read_summary(path) is None  # not a whole summary: its model refuses it
    path.write_bytes(codec.encode_summary(msgspec.to_builtins(summary(True, 90.0))))
    assert read_summary(path, since=time.time() + 1) is None  # an earlier run's summary never stops `up`
    path.write_text("[1, 2")
    assert read_summary(path) is None and read_summary(tmp_path / "nothing.json") is None


@pytest.mark.timeout(300)
def test_up_stops_at_max_updates_then_evaluates_the_final_checkpoint(upr: Up) -> None:
    """A budget in updates is exact (the learner stops at it), and a budget-ended run gets the paper's
    protocol on its final checkpoint in final-eval.json, whose figure `up` prints last."""
    from common.agent.evaluation import check_eval_json

    upr.start("--max-updates", "15", "--final-eval-tests", "1", actors=1)
    assert upr.finish(timeout=240) == 0, upr.logs()
    assert checkpoint_counters(upr.run_dir)["updates"] == 15
    final = json.loads((upr.run_dir / "final-eval.json").read_text())
    check_eval_json(final)
    assert len(final["tests"]) == 1 and final["overall"]["episodes"] == 30 and final["noise_sigma"] == 0
    assert final["noise"] == {"sigma": 0.0, "width": 160, "height": 120, "format": "GRAY8"}
    assert final["seed"] == 12345 and final["checkpoint"].endswith("latest.pt")
    out = upr.output()
    assert "--max-updates 15 reached" in out
    last = out.strip().splitlines()[-1]
    assert last.startswith("final evaluation (final-eval.json, 30 episodes): success ")
    assert f"mean score {final['overall']['mean_score']:.1f}" in last
    assert final["spread"]["mean_score"] is None and "± - (sample std" in last  # one test: no spread
    upr.assert_clean()


def test_up_waits_for_the_router_to_listen_instead_of_a_fixed_sleep(tmp_path: Path) -> None:
    import socket

    from services.up import Child, wait_listening

    child = Child(
        "sleeper", "router", [sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "s.log"
    )
    child.start()
    try:
        endpoint = bus.free_tcp_endpoint()
        started = time.monotonic()
        assert not wait_listening(endpoint, child, timeout_s=0.5)  # nothing listens: gives up at the timeout
        assert 0.4 < time.monotonic() - started < 5
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        with socket.socket() as server:
            server.bind((host, int(port)))
            server.listen()
            assert wait_listening(endpoint, child, timeout_s=5)
        child.stop(timeout_s=0)
        started = time.monotonic()
        assert not wait_listening(endpoint, child, timeout_s=5)  # the child is gone: no wait at all
        assert time.monotonic() - started < 1
    finally:
        child.stop(timeout_s=0)
