"""Faults injected for real, and backpressure (load beyond what the learner takes).

:class:`TestFaultsUnderUp` runs one ``ncpdoom up`` (a router, the learner, two actors, the monitor, each
its own process) and injects one fault per test, in file order, each test waiting for the run to be
healthy again: an actor SIGKILLed, a ViZDoom engine SIGKILLed, an engine SIGSTOPped (its actor hangs
with its liveliness token held), the monitor, the router and the learner SIGKILLed. A client session
in this process watches the run as any Zenoh client would (stats, episodes, heartbeats, summaries and
every weights message). :func:`test_backpressure_with_four_actors_keeps_memory_flat` runs a learner
slower than four actors and samples every process's RSS. The other tests need no service process:
a checkpoint writer SIGKILLed at random moments, the published-version high-water mark, the policy-lag
limit, the actors' bounded buffer and ``up``'s hung-actor rule.

Figures (recovery times, versions, drops, memory peaks) are printed as ``fault-figure`` lines
(``pytest -s``) and written to the JSON file named by ``NCPDOOM_FAULT_FIGURES`` when it is set; they
are the numbers of docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import psutil
import pytest
import zenoh
from helpers import Feeds, UpProcess, blank_sequence, cheap, merged, set_args, tiny_learner_config
from processes import REPO, Collector, assert_all_gone, command_lines, stop_tree, tree

from common.agent.models import build_model, state_dict_to_numpy
from common.config import NetConfig, load_config
from common.learning.checkpoint import (
    CHECKPOINT_DIR,
    LATEST,
    load_checkpoint,
    load_latest_checkpoint,
    load_version_mark,
    save_version_mark,
)
from common.metrics.run_metrics import RunMetrics
from common.sequences import Sequence
from common.wire import codec, keys
from common.wire.schema import ActorFigures, Summary
from services import bus
from services.bench.shared import synthetic_sequences

RUN = "faults"

# Cheap settings (tests/helpers.py's CHEAP) plus what the faults need: frequent checkpoints (the learner
# is killed between two), a short heartbeat staleness (the hung actor), and a small actor buffer (its
# drops are seen within a learner outage of a few seconds).
FAST = cheap(
    RUN,
    learn={"checkpoint_every_s": 3},
    actor={"buffer_sequences": 16},
    monitor={"stale_after_s": 4},
)
MODEL = load_config(environ={}).model.name  # what `up` runs without --model

FIGURES: dict[str, Any] = {}


def figure(name: str, value: Any) -> None:
    """Record one measured figure (printed, and kept for NCPDOOM_FAULT_FIGURES)."""
    FIGURES[name] = round(value, 3) if isinstance(value, float) else value
    print(f"fault-figure {name} = {FIGURES[name]}")
    path = os.environ.get("NCPDOOM_FAULT_FIGURES")
    if path:
        old = json.loads(Path(path).read_text()) if Path(path).is_file() else {}
        Path(path).write_text(json.dumps({**old, **FIGURES}, indent=1, sort_keys=True) + "\n")


def with_changes(**sections: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return merged(FAST, **sections)


def engines_of(proc: psutil.Process) -> list[psutil.Process]:
    with contextlib.suppress(psutil.Error):
        return [p for p in proc.children(recursive=True) if os.path.basename(p.exe()) == "vizdoom"]
    return []


class UpRun(UpProcess, Feeds):
    """One ``ncpdoom up`` on a free router port, watched by a client session in this process."""

    wait_s = 60.0
    grace_s = 10.0

    def __init__(self, base: Path, settings: dict[str, dict[str, Any]]) -> None:
        UpProcess.__init__(self, base)
        Feeds.__init__(self)
        self.settings = settings
        self.session: zenoh.Session | None = None
        # (version, digest, arrival time) of every weights message: the tensors are checked, then let go.
        self.weights = Collector(
            lambda b: ((m := codec.decode_weights(b, model_name=MODEL)).version, m.digest, time.time())
        )

    def start(self, *extra: str, actors: int = 2) -> None:
        self.launch("--actors", str(actors), "--print-every", "5", *extra, *set_args(self.settings))
        net = NetConfig(run=RUN, connect=[self.endpoint], connect_timeout_s=60)
        self.session = bus.open_session(net)  # waits for `up`'s router
        self.subscribe(self.session, RUN, {keys.weights(RUN): self.weights})

    # -- looking at it ---------------------------------------------------------------------------

    def fresh_summary(self, after: float) -> dict[str, Any] | None:
        s = self.summary()
        return s if s is not None and s["time"] > after else None

    def child(self, name: str) -> psutil.Process:
        """`up`'s child running ``name``: ``router``, ``learner``, ``monitor`` or an actor id."""
        assert self.proc is not None
        needle = f"services.{name} " if name in ("router", "learner", "monitor") else f"--id {name} "
        for p in psutil.Process(self.proc.pid).children():
            with contextlib.suppress(psutil.Error):
                if needle in " ".join(p.cmdline()) + " ":
                    return p
        raise AssertionError(f"`up` runs no {name}:\n{command_lines(tree(self.proc.pid))}")

    def actor_state(self, s: dict[str, Any] | None, actor: str) -> str | None:
        return None if s is None else s["actors"].get(actor, {}).get("state")

    # -- ending it -------------------------------------------------------------------------------

    def stop(self) -> int:
        """SIGINT (Ctrl-C) and wait: `up`'s exit status."""
        assert self.proc is not None
        self.snapshot()
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(90)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"`up` did not stop in 90 s\n{self.logs()}") from None

    def close(self) -> None:
        self.unsubscribe()
        if self.session is not None:
            self.session.close()
        UpProcess.close(self)


def episodes_total(s: dict[str, Any]) -> int:
    return sum(s[m]["episodes"] + s[m]["aborted"] for m in ("train", "eval"))


# ----------------------------------------------------------------------------------- faults under `up`


@pytest.fixture(scope="class")
def chaos(tmp_path_factory: pytest.TempPathFactory) -> Iterator[UpRun]:
    run = UpRun(tmp_path_factory.mktemp("faults"), FAST)
    try:
        run.start("--restarts", "6")
        run.wait(
            lambda: (
                (s := run.summary()) is not None
                and s["actors_alive"] == 2
                and (s["learner"]["policy_version"] or 0) >= 3
            ),
            "the run training (two actors, some weights published)",
            timeout=180,
        )
        yield run
        assert run.stop() == 0, run.logs()  # every fault survived: `up` did not give up
        assert "FAILED" not in run.output()
    finally:
        run.close()


@pytest.mark.slow
@pytest.mark.timeout(900)
class TestFaultsUnderUp:
    """One `up` run for every fault, in this order; each test leaves the run healthy."""

    def test_a_killed_actor_is_replaced_and_acts_with_the_current_weights(self, chaos: UpRun) -> None:
        c = chaos
        c.wait(lambda: c.actor_state(c.summary(), "actor-0") == "alive", "actor-0 alive")
        victim = c.child("actor-0")
        engines = engines_of(victim)
        assert engines, "the actor runs no engine"
        before = c.stats.require_latest("learner stats")
        before_log = c.log("actor-0")
        victim.kill()  # SIGKILL
        killed = time.time()
        gone = c.wait(
            lambda: s if (s := c.fresh_summary(killed)) and c.actor_state(s, "actor-0") == "gone" else None,
            "the monitor to show actor-0 gone",
            timeout=15,
        )
        assert gone["actors_alive"] == 1
        c.wait(lambda: "actor-0 exited with -9: restart" in c.output(), "`up` to restart actor-0")
        assert_all_gone([victim, *engines], grace_s=10)  # the orphaned engine went with its group
        back = c.wait(
            lambda: (
                s
                if (s := c.fresh_summary(gone["time"]))
                and c.actor_state(s, "actor-0") == "alive"
                and s["actors_alive"] == 2
                else None
            ),
            "actor-0 alive again",
            timeout=120,
        )
        opened = re.compile(r"actor-0: (?:started with weights version (\d+)|no learner answered)")
        started = c.wait(
            lambda: opened.findall(c.log("actor-0"))[len(opened.findall(before_log)) :],
            "the new actor-0 to ask the learner for its weights",
        )
        first = c.wait(
            lambda: next((e for e in c.episodes.values() if e.actor == "actor-0" and e.time > killed), None),
            "the new actor-0's first episode",
        )
        # The learner trained on while the actor was away (its replay and the other actor).
        during = [s for s in c.stats.values() if killed <= s.time <= back["time"]]
        assert during and during[-1].updates > before.updates, "the learner stopped training"
        assert started[0], "the new actor-0 started without the learner's weights"
        got = int(started[0])
        assert got >= before.policy_version > 0, "the new actor did not start with the current weights"
        assert first.policy_version >= got
        published = max(v for v, _, t in c.weights.values() if t <= first.time)
        figure("actor_kill.summary_shows_gone_s", gone["time"] - killed)
        figure("actor_kill.summary_shows_back_s", back["time"] - killed)
        figure("actor_kill.learner_updates_during_outage", during[-1].updates - before.updates)
        figure("actor_kill.new_actor_start_version", got)
        figure("actor_kill.first_episode_versions_behind_latest", published - first.policy_version)

    def test_an_engine_crash_aborts_the_episode_and_the_actor_goes_on(self, chaos: UpRun) -> None:
        c = chaos
        actor = c.child("actor-1")
        (engine,) = engines_of(actor)
        c.wait(lambda: any(e.actor == "actor-1" for e in c.episodes.values()), "an episode of actor-1")
        crashes = re.compile(r"ViZDoom engine crashed during (a step|new_episode)")
        before = len(crashes.findall(c.log("actor-1")))
        killed = time.time()  # before the kill: the actor may see the crash before this thread runs again
        engine.kill()  # SIGKILL the ViZDoom engine under the running actor
        during = c.wait(
            lambda: crashes.findall(c.log("actor-1"))[before:], "actor-1 to log the crash", timeout=30
        )[0]
        logged = time.time()  # the actor logs the crash before it restarts the engine

        def after() -> list[Any]:
            return [e for e in c.episodes.values() if e.actor == "actor-1" and e.time > logged]

        c.wait(lambda: any(not e.aborted for e in after()), "actor-1 finishing episodes after the crash")
        assert actor.is_running() and "actor-1 exited" not in c.output(), "the actor was restarted"
        new = engines_of(actor)
        assert len(new) == 1 and new[0].pid != engine.pid

        def aborted() -> list[Any]:
            return [e for e in c.episodes.values() if e.actor == "actor-1" and e.aborted and e.time > killed]

        if during == "new_episode":
            # The kill landed between two episodes (the actor was starting the next one): none was cut short.
            assert not aborted(), "an episode was aborted by a crash between episodes"
            return
        (first,) = c.wait(aborted, "the aborted episode from actor-1")
        # No ``success`` check: basic's map ends a few tics after the kill, so a crash in that gap aborts
        # an episode that already counts as a success (CI saw one: 8 steps, 1 kill, aborted; in 300 random
        # episodes here, 27 of the 195 with a kill had a step between the kill and the end).
        assert first.steps >= 1
        s = c.wait(
            lambda: (x := c.fresh_summary(first.time)) and x["train"]["aborted"] + x["eval"]["aborted"] and x,
            "the summary to count the aborted episode",
        )
        mode = s[first.mode]
        window = [e for e in c.episodes.values() if e.mode == first.mode and not e.aborted]
        assert mode["aborted"] >= 1 and mode["episodes"] <= len(window) + mode["aborted"]
        figure("engine_kill.aborted_episode_after_s", first.time - killed)
        figure("engine_kill.aborted_episode_steps", first.steps)

    def test_a_hung_actor_is_reported_and_restarted(self, chaos: UpRun) -> None:
        c = chaos
        c.wait(lambda: c.actor_state(c.summary(), "actor-0") == "alive", "actor-0 alive")
        actor = c.child("actor-0")
        c.wait(lambda: engines_of(actor), "actor-0's engine")
        (engine,) = engines_of(actor)
        # SIGSTOP the engine: the actor's main thread blocks in make_action, its Zenoh threads keep the
        # session and the liveliness token; only the heartbeats stop.
        seen = len(c.output())
        os.kill(engine.pid, signal.SIGSTOP)
        stopped = time.time()
        try:
            hung = c.wait(
                lambda: (
                    s if (s := c.fresh_summary(stopped)) and c.actor_state(s, "actor-0") == "hung" else None
                ),
                "the monitor to report actor-0 hung",
                timeout=30,
            )
            c.wait(lambda: "actor-0 hung (token held" in c.output(), "`up` to report the hang", timeout=20)
            reported = time.time()
            # `up` may kill it as soon as it reads the same summary: what must not come first is an exit.
            since = c.output()[seen:]
            exited = since.find("actor-0 exited with")
            assert exited < 0 or exited > since.index("actor-0 hung (token held"), (
                f"the actor died instead of hanging:\n{since}"
            )
            assert_all_gone([actor, engine], grace_s=10)  # SIGKILLed, the stopped engine with it
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(engine.pid, signal.SIGCONT)
        back = c.wait(
            lambda: (
                s if (s := c.fresh_summary(reported)) and c.actor_state(s, "actor-0") == "alive" else None
            ),
            "a new actor-0 alive",
            timeout=120,
        )
        line = re.search(r"actor-0 hung \(token held, no heartbeat for (\d+) s\)", c.output())
        assert line, c.output()
        figure("hang.summary_shows_hung_s", hung["time"] - stopped)
        figure("hang.up_restarts_after_s", reported - stopped)
        figure("hang.up_reported_silence_s", int(line.group(1)))
        figure("hang.new_actor_alive_after_s", back["time"] - stopped)

    def test_a_restarted_monitor_rebuilds_its_figures(self, chaos: UpRun) -> None:
        c = chaos
        before = c.wait(c.summary, "a summary")
        monitor = c.child("monitor")
        monitor.kill()
        killed = time.time()
        rows = len((c.run_dir / "episodes.csv").read_text().splitlines()) - 1
        c.wait(lambda: "monitor exited with -9: restart" in c.output(), "`up` to restart the monitor")
        after = c.wait(
            lambda: s if (s := c.fresh_summary(killed)) and s["uptime_s"] < time.time() - killed else None,
            "a summary from the new monitor",
            timeout=120,
        )
        assert after["monitor"]["restored_episodes"] >= rows >= episodes_total(before) > 0
        for mode in ("train", "eval"):  # the windows hold at least what they held (the window is 1000)
            assert after[mode]["episodes"] >= before[mode]["episodes"]
            assert after[mode]["window_episodes"] >= before[mode]["window_episodes"]
        c.wait(
            lambda: (
                (s := c.summary())
                and episodes_total(s) > episodes_total(after)
                and s["actors_alive"] == 2
                and s["learner"]["updates"] is not None
            ),
            "the new monitor counting new episodes, the actors and the learner",
        )
        sent = [e for e in c.episodes.values() if e.time <= after["time"]]
        figure("monitor_kill.first_summary_after_s", after["time"] - killed)
        figure("monitor_kill.restored_episodes", after["monitor"]["restored_episodes"])
        figure("monitor_kill.episodes_missed_while_down", len(sent) - episodes_total(after))

    def test_a_restarted_router_is_rejoined_by_every_process(self, chaos: UpRun) -> None:
        c = chaos
        c.wait(lambda: (s := c.summary()) and s["actors_alive"] == 2, "both actors alive")
        pids = {n: c.child(n).pid for n in ("learner", "monitor", "actor-0", "actor-1")}
        before = c.stats.require_latest("learner stats")
        router = c.child("router")
        router.kill()
        killed = time.time()
        c.wait(lambda: "router exited with -9: restart" in c.output(), "`up` to restart the router")
        stats = c.wait(
            lambda: (
                s
                if (s := c.stats.require_latest("learner stats")).time > killed and s.updates > before.updates
                else None
            ),
            "learner stats again, updates rising",
            timeout=90,
        )
        episode = c.wait(
            lambda: next((e for e in c.episodes.values() if e.time > killed), None), "episodes again"
        )
        s = c.wait(
            lambda: (
                (x := c.fresh_summary(killed))
                and x["actors_alive"] == 2
                and x["learner"]["alive"]
                and x["env_steps"] > 0
                and x
            ),
            "a summary with every process alive",
        )
        later = c.wait(
            lambda: x if (x := c.stats.require_latest("learner stats")).env_steps > stats.env_steps else None,
            "experience reaching the learner",
        )
        assert {n: c.child(n).pid for n in pids} == pids, "a process other than the router was restarted"
        figure("router_kill.stats_again_after_s", stats.time - killed)
        figure("router_kill.episodes_again_after_s", episode.time - killed)
        figure("router_kill.summary_all_alive_after_s", s["time"] - killed)
        figure("router_kill.experience_again_after_s", later.time - killed)

    def test_a_killed_learner_resumes_and_no_version_goes_back(self, chaos: UpRun) -> None:
        c = chaos
        latest = c.run_dir / CHECKPOINT_DIR / LATEST

        def ahead() -> bool:  # versions published since the last checkpoint: what the old code reused
            with contextlib.suppress(Exception):
                ck = load_checkpoint(latest)["counters"]["policy_version"]
                return c.stats.require_latest("learner stats").policy_version >= ck + 4
            return False

        c.wait(ahead, "a checkpoint, and versions published after it")
        learner = c.child("learner")
        dropped_before = {b.id: b.dropped for b in c.beats.values() if b.role == "actor"}  # the latest each
        flushes = {a: c.log(a).count("a learner is back: sending") for a in ("actor-0", "actor-1")}
        learner.kill()
        killed = time.time()
        learner.wait(10)  # gone: no checkpoint write can still be in flight
        ckpt = load_checkpoint(latest)  # final: its writer is dead
        counters = ckpt["counters"]
        c.wait(lambda: "learner exited with -9: restart" in c.output(), "`up` to restart the learner")
        held = c.wait(
            lambda: [
                b
                for b in c.beats.values()
                if b.role == "actor" and b.time > killed and b.dropped > dropped_before.get(b.id, 0)
            ],
            "the actors holding experience back, dropping the oldest",
            timeout=60,
        )
        assert max(b.buffered for b in held) <= FAST["actor"]["buffer_sequences"]
        # The dead learner's last message may arrive after the kill, and it may have recorded a version
        # it never got out; so the restarted learner's weights are told apart by version, not by time:
        # the old one never published above the mark the new one reports.
        marked = re.compile(r"versions up to (\d+) were published after that checkpoint")
        found = c.wait(
            lambda: marked.findall(c.log("learner")),
            "the restarted learner to report the versions published after the checkpoint",
            timeout=120,
        )
        mark = int(found[-1])
        published = max(v for v, _, _ in c.weights.values() if v <= mark)
        assert published > counters["policy_version"], "nothing published after the checkpoint"
        first = c.wait(
            lambda: min((w for w in c.weights.values() if w[0] > mark), default=None),
            "weights from the restarted learner",
            timeout=120,
        )
        version, digest, _ = first
        assert version == mark + 1, f"resumed at version {version}, versions up to {mark} were used"
        assert digest == codec.weights_digest(state_dict_to_numpy(ckpt["model_state"])), (
            "the first weights after the restart are not the checkpoint's"
        )
        versions = [v for v, _, _ in c.weights.values()]
        assert versions == sorted(set(versions)), "a weights version went backwards or repeated"
        log = c.log("learner")
        assert f"{counters['updates']} updates, policy version {counters['policy_version']}" in log, log
        assert mark in (published, published + 1), f"mark {mark}, last published {published}"
        resumed = c.wait(
            lambda: [s for s in c.stats.values() if s.time > killed], "stats from the restarted learner"
        )
        assert resumed[0].updates >= counters["updates"]
        assert resumed[0].env_steps >= counters["env_steps"]
        all_versions = [s.policy_version for s in c.stats.values()]
        assert all_versions == sorted(all_versions), "the learner's version went backwards"
        # The actors take the new weights at once (not ignored as "older"), and send what they held.
        for actor in ("actor-0", "actor-1"):

            def acting(a: str = actor) -> bool:
                return any(
                    b.id == a and b.time > first[2] and b.policy_version > published for b in c.beats.values()
                )

            def sending(a: str = actor) -> bool:
                return c.log(a).count("a learner is back: sending") > flushes[a]

            c.wait(acting, f"{actor} acting with the restarted learner's weights")
            c.wait(sending, f"{actor} sending what it held")
        after = c.wait(
            lambda: (
                s if (s := c.stats.require_latest("learner stats")).env_steps > resumed[0].env_steps else None
            ),
            "experience flowing again",
        )
        s = c.wait(
            lambda: (
                x
                if (x := c.fresh_summary(after.time))
                and sum(a.get("dropped_sequences") or 0 for a in x["actors"].values())
                else None
            ),
            "the actors' drops in the summary",
        )
        adopted = min(
            b.time
            for b in c.beats.values()
            if b.role == "actor" and b.time > first[2] and b.policy_version > published
        )
        figure("learner_kill.checkpoint_version", counters["policy_version"])
        figure("learner_kill.published_before_kill", published)
        figure("learner_kill.first_version_after_restart", version)
        figure("learner_kill.first_weights_after_s", first[2] - killed)
        figure("learner_kill.actors_adopt_after_s", adopted - killed)
        last_updates = max(x.updates for x in c.stats.values() if x.time <= killed)
        figure("learner_kill.updates_lost_since_checkpoint", last_updates - counters["updates"])
        figure("learner_kill.actor_held_max", max(b.buffered for b in held))
        figure(
            "learner_kill.actor_dropped_sequences",
            {k: v.get("dropped_sequences") for k, v in s["actors"].items() if v["state"] == "alive"},
        )


# ----------------------------------------------------------------------------------------- backpressure


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_backpressure_with_four_actors_keeps_memory_flat(tmp_path: Path) -> None:
    """A learner slower than four actors: the ingest queue drops the oldest messages (counted), sequences
    beyond the policy-lag limit are refused (counted), replay stays at capacity, memory stays flat."""
    from services.memcheck import sample_tree, verdict

    settings = with_changes(  # the replay-ratio limiter off: it would hold the actors to the learner's pace
        learn={
            "batch_size": 32,
            "ingest_queue": 2,
            "max_policy_lag": 1,
            "publish_every": 1,
            "rate_limit": False,
        },
        replay={"capacity": 200},
    )
    run = UpRun(tmp_path, settings)
    try:
        run.start("--restarts", "0", actors=4)
        capacity = settings["replay"]["capacity"]
        run.wait(
            lambda: (
                (s := run.summary())
                and s["actors_alive"] == 4
                and (s["learner"]["replay_size"] or 0) >= capacity
                and s
            ),
            "four actors and a full replay",
            timeout=240,
        )
        assert run.proc is not None
        samples, start = [], time.monotonic()
        while time.monotonic() - start < 60:
            run.wait(lambda: True, "`up` running")
            samples.append(sample_tree(run.proc.pid, time.monotonic() - start))
            time.sleep(2.0)  # the sampling period: memory is watched over a set minute, not awaited
        v = verdict(samples, tolerance=0.1, slack_mb=30)
        # The actors' own sequences exceed the lag limit only when they wait long enough (a loaded
        # machine); a sender that stopped adopting weights, with sequences of version 0, always does.
        stale_actor = "stale-0"
        cfg = load_config(overrides=[o for o in set_args(settings) if o != "--set"], environ={})
        state_size = build_model(cfg.model, cfg.env.frame_size).state_size
        assert run.session is not None
        publisher = bus.bulk_publisher(run.session, keys.experience(RUN, stale_actor))
        for k in range(150):  # fresh sequences each time (exact repeats are refused as replays)
            if run.stats.require_latest("learner stats").stale_sequences > 0:
                break
            seqs = synthetic_sequences(2, cfg.replay.seq_len, cfg.env.frame_size, state_size, seed=k)
            publisher.put(codec.encode_experience(stale_actor, seqs))
            time.sleep(0.2)  # a sending rate (the learner must fall behind), not a wait for something
        run.wait(
            lambda: run.stats.require_latest("learner stats").stale_sequences > 0, "stale sequences refused"
        )
        stats = run.stats.require_latest("learner stats")
        s = run.wait(
            lambda: (
                (x := run.summary()) and (x["learner"]["stale_sequences"] or 0) >= stats.stale_sequences and x
            ),
            "the summary's stale count",
        )
        assert s["actors_alive"] == 4 and s["learner"]["alive"], "a process died under load"
        assert stats.dropped_messages > 0, "the learner kept up: no backpressure at all"
        assert stats.stale_sequences > 0
        assert stats.replay_size <= capacity
        assert samples[-1].processes >= samples[0].processes  # 4 actors + engines + services throughout
        figure("backpressure.samples", v.samples)
        figure("backpressure.peak_rss_mib_by_third", [round(p) for p in v.thirds_peak_mib])
        figure("backpressure.learner_peak_rss_mib_by_third", [round(p) for p in v.role_peaks_mib["learner"]])
        figure("backpressure.dropped_messages", stats.dropped_messages)
        figure("backpressure.stale_sequences", stats.stale_sequences)
        figure("backpressure.env_steps_per_s", s["env_steps_per_s"])
        figure("backpressure.updates_per_s", stats.updates_per_s)
        assert v.flat, f"memory grew: peaks by third {v.thirds_peak_mib} MiB, limit {v.limit_mib:.0f}"
        assert run.stop() == 0, run.logs()
    finally:
        run.close()


# ------------------------------------------------------------------------------ without service processes

WRITER = textwrap.dedent(
    """
    import sys, torch
    from common.learning.checkpoint import save_run_checkpoint, save_version_mark
    run_dir, i = sys.argv[1], int(sys.argv[2])
    w = torch.zeros(4_000_000)  # 16 MB a write: long enough to be interrupted
    while True:
        save_version_mark(run_dir, i)
        w[0] = w[-1] = i
        save_run_checkpoint(run_dir, model_state={"w": w}, target_state={}, optimizer_state={},
                            counters={"updates": i, "policy_version": i}, config={})
        print(i, flush=True)
        i += 1
    """
)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_checkpoint_writer_killed_at_random_moments_never_leaves_a_bad_latest(tmp_path: Path) -> None:
    """Real writes of a 16 MB checkpoint, SIGKILLed from outside at random moments
    (tests/learning/test_checkpoint.py
    covers the same with the write cut at chosen points): latest.pt always loads and is the newest
    finished write or the one being written, and the version mark always reads."""
    rng = random.Random(6)
    done, interrupted, kills = -1, 0, 0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    while interrupted < 4 and kills < 20:  # until 4 kills have landed inside a write (about half do)
        kills += 1
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(tmp_path), str(done + 1)],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None and proc.stderr is not None  # both piped
        try:
            first = proc.stdout.readline()  # one full write, then kill it somewhere in the following ones
            assert first, proc.stderr.read()
            time.sleep(rng.uniform(0.0, 0.4))  # the kill at a random moment is the test itself
            proc.kill()
            proc.wait()
            lines = [first, *proc.stdout.readlines()]
        finally:
            stop_tree(proc)
            proc.stdout.close()
            proc.stderr.close()
        last = int(lines[-1])
        interrupted += any(".tmp-" in p.name for p in (tmp_path / CHECKPOINT_DIR).iterdir())
        loaded = load_latest_checkpoint(tmp_path)
        assert loaded is not None, "no checkpoint loaded"
        where, data = loaded
        assert where.name == LATEST, "latest.pt did not load"
        got = data["counters"]["updates"]
        assert last <= got <= last + 1, f"latest.pt holds {got}, the writer finished {last}"
        w = data["model_state"]["w"]
        assert w.shape == (4_000_000,) and float(w[0]) == float(w[-1]) == got and not w[1:-1].any()
        assert last <= load_version_mark(tmp_path) <= last + 1
        done = got
    assert interrupted >= 4, f"only {interrupted} of {kills} kills landed in a write: the test proves little"
    figure("checkpoint_kill.kills", kills)
    figure("checkpoint_kill.kills_mid_write", interrupted)


def test_the_version_mark_survives_and_is_read_back(tmp_path: Path) -> None:
    assert load_version_mark(tmp_path) == 0  # a fresh run
    save_version_mark(tmp_path, 41)
    save_version_mark(tmp_path, 42)
    assert load_version_mark(tmp_path) == 42
    assert [p.name for p in tmp_path.iterdir()] == ["published_version.json"]  # no temp file left
    (tmp_path / "published_version.json").write_text('{"policy_version": ')  # torn by hand
    assert load_version_mark(tmp_path) == 0
    (tmp_path / "published_version.json").write_text('{"policy_version": -3}')
    assert load_version_mark(tmp_path) == 0


def test_a_resumed_learner_publishes_above_every_version_it_published(tmp_path: Path) -> None:
    from services.learner.service import LearnerService

    cfg = tiny_learner_config(50)
    first = LearnerService(cfg, tmp_path)
    for _ in range(3):
        first.encode_weights()
    first.checkpoint()  # at version 3
    for _ in range(5):
        first.encode_weights()  # 4..8 published, then the process dies before the next checkpoint
    assert load_version_mark(tmp_path) == 8
    second = LearnerService(cfg, tmp_path)
    assert second.learner.updates == first.learner.updates and second.policy_version == 8
    payload = second.encode_weights()
    assert codec.decode_weights(payload, model_name="gru").version == 9  # an actor at 8 takes it
    # Killed before any checkpoint at all: fresh weights, but versions still continue.
    other = tmp_path / "other"
    LearnerService(cfg, other).encode_weights()
    assert LearnerService(cfg, other).policy_version == 1


def make_seq(version: int, cfg: Any, state_size: int) -> Sequence:
    return blank_sequence(
        cfg.replay.seq_len, cfg.env.frame_size, state_size, first=False, policy_version=version
    )


def test_the_learner_refuses_sequences_beyond_the_policy_lag_and_counts_them(tmp_path: Path) -> None:
    from services.learner.service import LearnerService

    cfg = tiny_learner_config(50, max_policy_lag=5)
    service = LearnerService(cfg, tmp_path)
    service.policy_version = 20
    s = service.learner.online.state_size
    msg = codec.encode_experience("a0", [make_seq(v, cfg, s) for v in (20, 15, 14, 3, 19)])
    assert service.ingest([msg]) == 3  # lags 0, 5 and 1 kept; 6 and 17 refused
    assert len(service.replay) == 3 and service.stale == 2
    stats = codec.decode_stats(codec.encode_stats(service.stats(0.0, 0.0)))
    assert stats.stale_sequences == 2
    steps = service.env_steps
    assert steps == 5 * (cfg.replay.seq_len - cfg.replay.burn_in)  # received steps count them all
    unlimited = LearnerService(tiny_learner_config(50, max_policy_lag=0), tmp_path / "u")
    unlimited.policy_version = 1000
    assert unlimited.ingest([msg]) == 5 and unlimited.stale == 0


def test_the_actor_buffer_is_bounded_and_drops_the_oldest() -> None:
    from services.actor.service import ExperienceBuffer

    cfg = load_config(overrides={"replay.seq_len": 2, "replay.burn_in": 0, "env.frame_size": 16}, environ={})
    buf = ExperienceBuffer(4)
    assert buf.add([make_seq(v, cfg, 1) for v in range(3)]) == 0
    assert buf.add([make_seq(v, cfg, 1) for v in range(3, 10)]) == 6
    assert len(buf) == 4 and buf.dropped == 6
    assert [q.policy_version for q in buf.take(3)] == [6, 7, 8]  # the newest kept, oldest first
    assert [q.policy_version for q in buf.take(3)] == [9] and len(buf) == 0


def test_up_restarts_an_actor_only_on_a_fresh_hung_report(tmp_path: Path) -> None:
    from services.up import Child, hung_children

    class Running(Child):
        def running(self) -> bool:
            return True

    now = time.monotonic()  # `up`'s clock; a summary's own time is the monitor's wall clock
    a0 = Running("actor-0", "actor", [], tmp_path / "a0.log", started_at=now - 60)
    a1 = Running("actor-1", "actor", [], tmp_path / "a1.log", started_at=now - 60)
    young = Running("actor-2", "actor", [], tmp_path / "a2.log", started_at=now - 2)
    mon = Running("monitor", "monitor", [], tmp_path / "m.log", started_at=now - 60)
    kids: list[Child] = [a0, a1, young, mon]

    def summary(t: float, **states: str) -> Summary:
        built = RunMetrics("r").summary(t)
        one = ActorFigures(False, "gone", 0, 0, 0.0, None, None, 0, 0, 0, False)
        actors = {
            k.replace("_", "-"): msgspec.structs.replace(one, state=v, last_seen=t - 7)
            for k, v in states.items()
        }
        return msgspec.structs.replace(built, actors=actors)

    wall = time.time()
    s = summary(wall, actor_0="hung", actor_1="alive", actor_2="hung", monitor="hung")
    # not the one started 2 s ago, not a non-actor; silent for 7 s by the monitor's clock
    assert hung_children(s, kids, now, 4.0, seen_at=now) == [(a0, 7.0)]
    assert hung_children(s, kids, now, 4.0, seen_at=now - 30) == []  # read long ago: a stale summary
    assert hung_children(summary(wall, actor_0="gone"), kids, now, 4.0) == []  # gone: up sees it exit
    assert hung_children(None, kids, now, 4.0) == [] and hung_children(summary(wall), kids, now, 4.0) == []
    # The monitor's wall clock stepped an hour either way: the same decision, the same silence.
    for step in (3600.0, -3600.0):
        stepped = summary(wall + step, actor_0="hung", actor_1="alive")
        assert hung_children(stepped, kids, now, 4.0, seen_at=now - 1) == [(a0, 8.0)]
