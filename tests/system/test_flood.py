"""A live flood of malformed messages on every key a running service subscribes to.

A router, the monitor (with its dashboard, so it takes previews too), the learner, one actor and an idle
inference service run as their own processes over real Zenoh on loopback, training. A client session in
this process then sends, paced but with congestion control BLOCK so that nothing is lost on the way,
thousands of malformed messages of every kind (tests/badwire.py: each one checked refused by the very
decoder its receiver uses) on every key those processes listen to, plus replays of real messages,
messages whose sender does not match their key, oversized ones, liveliness tokens with impossible names
and queries with garbage payloads. Then it checks that no process died, that every refusal was counted
(exactly where the channel in between is a FIFO: the learner's experience, the monitor's episodes, stats,
heartbeats and tokens, the inference service's observations; the oversized ones as dropped unread), that
nothing bad reached the replay or the model (the replay holds exactly the valid sequences the actor
sent; the actor only ever acts with versions the learner published), and that training carries on.
The figures are printed as ``flood-figure`` lines (``pytest -s``), and written to the JSON file named
by ``NCPDOOM_FLOOD_FIGURES``.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import random
import re
import socket
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from badwire import CHEAP, Geometry, Wire, corpus
from processes import Collector, routed_client, wait_for

from common.config import LearnConfig, load_config
from common.wire import codec, keys, schema

RUN = "flood"
ACTOR = "actor-0"
PER_KIND = 1000  # malformed messages of each kind (obs: puts; queries come on top)
SETTINGS: dict[str, dict[str, Any]] = {
    "env": {"timeout_tics": 120},
    "replay": {"seq_len": 6, "burn_in": 2, "min_size": 8, "capacity": 4000},
    "learn": {"batch_size": 4, "replay_ratio": 2.0, "publish_every": 2, "checkpoint_every_s": 600},
    "actor": {"envs": 1, "eval_share": 0.3, "send_sequences": 2, "send_interval_s": 0.2},
    "monitor": {"period_s": 0.5, "print_period_s": 0, "window": 1000, "tensorboard": False},
    "net": {"run": RUN, "connect_timeout_s": 30},
}
SETTINGS["learn"]["ingest_queue"] = 20_000  # the flood must be refused, not dropped, to be counted exactly
if "max_policy_lag" in LearnConfig.model_fields:
    SETTINGS["learn"]["max_policy_lag"] = 0  # no stale refusals: the replay holds every valid sequence


def overrides(http_port: int) -> list[str]:
    out = []
    for section, values in {**SETTINGS, "monitor": {**SETTINGS["monitor"], "http_port": http_port}}.items():
        for name, value in values.items():
            out += ["--set", f"{section}.{name}={json.dumps(value)}"]
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Watch:
    """This process's view of the run: every valid message of the real services, and raw copies of a
    few of them to replay. Callbacks run on zenoh threads: decode, keep, never raise."""

    def __init__(self, session: zenoh.Session, geom: Geometry, expected: codec.TensorSpec) -> None:
        self.geom, self.expected = geom, expected
        self.lock = threading.Lock()
        self.sequences: dict[bytes, int] = {}  # digest of each valid experience message -> its sequences
        self.episodes: dict[bytes, schema.EpisodeRecord] = {}
        self.versions: dict[int, str] = {}  # weights version -> digest, as the learner published them
        self.raw: dict[str, list[bytes]] = collections.defaultdict(list)  # a few real payloads per kind
        self.stats = Collector(codec.decode_stats)
        self.beats = Collector(codec.decode_heartbeat)
        self.summaries = Collector(codec.decode_summary)
        self.entities = [
            session.declare_subscriber(keys.experience_all(RUN), self._experience),
            session.declare_subscriber(keys.episode_all(RUN), self._episode),
            session.declare_subscriber(keys.weights(RUN), self._weights),
            session.declare_subscriber(keys.stats(RUN), self._keep("stats", self.stats)),
            session.declare_subscriber(keys.heartbeat_all(RUN), self._keep("heartbeat", self.beats)),
            session.declare_subscriber(keys.summary(RUN), self.summaries),
        ]

    def _remember(self, kind: str, payload: bytes) -> None:
        if len(self.raw[kind]) < 40:
            self.raw[kind].append(payload)

    def _experience(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        g = self.geom
        try:
            msg = codec.decode_experience(
                payload, seq_len=g.seq_len, frame_size=g.frame_size, state_size=g.state_size
            )
        except codec.WireError:
            return  # the flood: the learner refuses it too
        with self.lock:
            self.sequences[hashlib.sha256(payload).digest()] = len(msg.sequences)
            self._remember("experience", payload)

    def _episode(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            rec = codec.decode_episode(payload)
        except codec.WireError:
            return
        if str(sample.key_expr) != keys.episode(RUN, rec.actor):
            return  # a spoof: the monitor refuses it
        with self.lock:
            self.episodes[hashlib.sha256(payload).digest()] = rec
            self._remember("episode", payload)

    def _weights(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            msg = codec.decode_weights(payload, model_name="ncp", expected=self.expected)
        except codec.WireError:
            return
        with self.lock:
            self.versions[msg.version] = msg.digest
            self._remember("weights", payload)

    def _keep(self, kind: str, collector: Collector[Any]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            collector(sample)
            with self.lock:
                self._remember(kind, sample.payload.to_bytes())

        return on_sample

    def beat(self, role: str, id: str) -> schema.Heartbeat | None:
        """The newest heartbeat of role/id, by its own clock (a replayed old one is not the newest)."""
        mine = [b for k, b in self.beats.items() if k == keys.heartbeat(RUN, role, id) and b.id == id]
        return max(mine, key=lambda b: b.time, default=None)

    def valid_sequences(self) -> int:
        with self.lock:
            return sum(self.sequences.values())


class Flood:
    """Sends and counts: ``sent[kind]`` every message, ``expect[(receiver, reason)]`` exact refusals."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.sent: collections.Counter[str] = collections.Counter()
        self.expect: collections.Counter[tuple[str, str]] = collections.Counter()
        self.n = 0

    def put(self, key: str, payload: bytes, kind: str) -> None:
        if key not in self.pubs:
            self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        self.pubs[key].put(payload)
        self.sent[kind] += 1
        self.pace()

    def query(self, key: str, payload: bytes, kind: str) -> None:
        self.session.get(key, payload=payload, timeout=2.0)  # replies (if any) are not waited for
        self.sent[kind] += 1
        self.pace()

    def pace(self) -> None:
        self.n += 1
        if self.n % 100 == 0:
            time.sleep(0.03)  # at most ~3,000 messages/s: FIFO queues in between never fill

    def close(self) -> None:
        for pub in self.pubs.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()


def spoofed_obs(frame_size: int, i: int) -> bytes:
    frame = np.zeros((frame_size, frame_size), np.uint8)
    return codec.encode_obs(codec.ObsMsg(f"other-{i}", 0, 1, i, frame, True, 0.0, False, False, "train"))


def flood(f: Flood, watch: Watch, w: Wire, wv: Wire, rng: random.Random) -> None:
    """Every kind of bad message on every key the services listen to."""
    frame = w.geom.frame_size
    g = w.geom
    exp_limit = codec.experience_limit(g.seq_len, g.frame_size, g.state_size)
    # Experience (the learner): malformed, on other actors' keys and on the real actor's own key, and
    # replays of real messages (exact repeats: refused as replays). A mutation that made a payload
    # larger than the decoder's limit has it dropped unread, as oversize.
    for i, (_, p) in enumerate(corpus("experience", w, PER_KIND, rng)):
        f.put(keys.experience(RUN, ACTOR if i % 2 else f"flood-{i % 7}"), p, "experience")
        f.expect["learner", "oversize" if len(p) > exp_limit else "experience"] += 1
    for _, big in corpus("experience", w, 3, rng, ["oversized"]):  # dropped unread, counted as oversize
        f.put(keys.experience(RUN, "flood-big"), big, "experience")
        f.expect["learner", "oversize"] += 1
    for p in watch.raw["experience"][:20]:
        f.put(keys.experience(RUN, ACTOR), p, "experience replay")
        f.expect["learner", "experience"] += 1
    # Weights (the actor and the inference service; ring channels: counted, not exactly).
    for _, p in corpus("weights", wv, PER_KIND, rng):
        f.put(keys.weights(RUN), p, "weights")
    real = watch.raw["weights"][:5]
    for p in real:
        f.put(keys.weights(RUN), p, "weights replay")  # older versions: ignored, not applied
        tree = msgpack.unpackb(p)
        tree["version"] = 10**9 + rng.randrange(1000)  # a far-future version with the digest of another
        tree["digest"] = hashlib.sha256(p).hexdigest()
        f.put(keys.weights(RUN), msgpack.packb(tree), "weights")
    # Episodes, stats, heartbeats (the monitor): malformed, oversized, replayed, and sent under a key
    # that is not their sender's.
    for kind, key_of in (
        ("episode", lambda i: keys.episode(RUN, ACTOR if i % 2 else f"flood-{i % 5}")),
        ("stats", lambda i: keys.stats(RUN)),
        (
            "heartbeat",
            lambda i: keys.heartbeat(RUN, *(("actor", ACTOR), ("learner", "learner"), ("x", "y"))[i % 3]),
        ),
    ):
        bad = corpus(kind, w, PER_KIND, rng)
        large = corpus(kind, w, 3, rng, ["oversized"])  # dropped unread, counted as oversize
        for i, (_, p) in enumerate(bad + large):
            f.put(key_of(i), p, kind)
        over = sum(len(p) > codec.MAX_JSON_BYTES for _, p in bad)
        f.expect["monitor", kind] += len(bad) - over
        f.expect["monitor", "oversize"] += len(large) + over
        for p in watch.raw[kind][:10]:
            f.put(keys.stats(RUN) if kind == "stats" else key_of(1), p, f"{kind} replay")
            f.expect["monitor", kind] += 1
    for i in range(20):
        rec = schema.EpisodeRecord(f"spoof-{i}", i, True, 5, 20, 90.0, 1, "eval")
        f.put(keys.episode(RUN, ACTOR), codec.encode_episode(rec), "episode spoof")
        beat = schema.Heartbeat("actor", f"spoof-{i}", env_steps=10**6)
        f.put(keys.heartbeat(RUN, "actor", ACTOR), codec.encode_heartbeat(beat), "heartbeat spoof")
        f.expect["monitor", "episode"] += 1
        f.expect["monitor", "heartbeat"] += 1
    # Previews (the monitor's dashboard; a ring of 8: counted, not exactly).
    for i, (_, p) in enumerate(corpus("preview", w, PER_KIND, rng)):
        f.put(keys.preview(RUN, ACTOR if i % 2 else "flood-p"), p, "preview")
        f.expect["monitor", "oversize"] += len(p) > codec.MAX_PREVIEW_BYTES
    for _, p in corpus("preview", w, 3, rng, ["oversized"]):
        f.put(keys.preview(RUN, "flood-p"), p, "preview")
        f.expect["monitor", "oversize"] += 1
    # Observations (the inference service): puts and queries, malformed, oversized, or from another actor.
    obs_bad = corpus("obs", w, PER_KIND, rng)
    for i, (_, p) in enumerate(obs_bad):
        f.put(keys.obs(RUN, ACTOR if i % 2 else f"flood-{i % 3}"), p, "obs")
    for _, p in corpus("obs", w, 3, rng, ["oversized"]):
        f.put(keys.obs(RUN, ACTOR), p, "obs")
        f.expect["infer", "oversize"] += 1
    for _, p in corpus("obs", w, 300, rng):
        f.query(keys.obs(RUN, ACTOR), p, "obs query")
        f.expect["infer", "oversize" if len(p) > codec.MAX_STEP_BYTES else "obs"] += 1
    for i in range(20):
        f.put(keys.obs(RUN, ACTOR), spoofed_obs(frame, i), "obs spoof")
    over = sum(len(p) > codec.MAX_STEP_BYTES for _, p in obs_bad)
    f.expect["infer", "obs"] += len(obs_bad) - over + 20
    f.expect["infer", "oversize"] += over

    # Liveliness tokens no process could hold (names outside the key rules): each is refused twice by
    # the monitor, when it appears and when it goes.
    def refused_tokens() -> int:
        return watch.summaries.require_latest("summary")["monitor"]["reject_reasons"].get("alive", 0)

    before, tokens = refused_tokens(), []
    for i in range(200):
        tokens.append(f.session.liveliness().declare_token(f"ncpdoom/{RUN}/alive/bad name/{i}"))
        f.sent["liveliness token"] += 1
        f.pace()
    # Held until the monitor has seen each appear (and refused it), so that it sees each go too.
    wait_for(lambda: refused_tokens() >= before + len(tokens), "the monitor refusing the bad tokens", 60)
    for t in tokens:
        t.undeclare()
    f.expect["monitor", "alive"] += 2 * len(tokens)
    # Queries with garbage payloads on the learner's and the monitor's queryables (they ignore payloads).
    for _ in range(100):
        f.query(keys.weights(RUN), rng.randbytes(64), "weights query")
        f.query(keys.summary(RUN), rng.randbytes(64), "summary query")


@pytest.mark.timeout(420)
def test_a_flood_of_malformed_messages_is_refused_and_training_carries_on(tmp_path: Path) -> None:
    from common.agent.models import build_model, state_dict_to_numpy

    cfg = load_config(
        overrides=[f"{s}.{k}={json.dumps(v)}" for s, d in SETTINGS.items() for k, v in d.items()], environ={}
    )
    model = build_model(cfg.model, cfg.env.frame_size)
    expected = codec.tensor_spec(state_dict_to_numpy(model.state_dict()))
    geom = Geometry(seq_len=cfg.replay.seq_len, frame_size=cfg.env.frame_size, state_size=model.state_size)
    w = Wire(geom, actor=ACTOR)
    wv = Wire(geom, actor=ACTOR, expected=expected, version_base=10**6)  # would-be versions far ahead
    run_dir = tmp_path / "run"
    figures: dict[str, Any] = {}
    with routed_client(tmp_path, RUN) as (procs, endpoint, session):
        watch = Watch(session, geom, expected)
        common = ["--connect", endpoint, *overrides(free_port())]
        procs.start(
            "monitor", "-m", "services.monitor", *common, "--run-dir", str(run_dir), "--id", "monitor"
        )
        procs.start("learner", "-m", "services.learner", *common, "--run-dir", str(run_dir))
        procs.start("infer", "-m", "services.infer", *common, "--id", "infer-0")
        procs.start("actor", "-m", "services.actor", *common, "--id", ACTOR)
        names = {"router", "monitor", "learner", "infer", "actor"}  # those that must keep running

        def wait(probe: Any, what: str, timeout: float = 90.0) -> Any:
            return procs.wait_alive(probe, what, timeout, names)

        wait(lambda: (s := watch.stats.latest()) and s.updates >= 4 and s, "the learner training")
        wait(
            lambda: (b := watch.beat("actor", ACTOR)) and b.policy_version >= 2,
            "the actor on trained weights",
        )
        wait(lambda: watch.beat("infer", "infer-0"), "the inference service")
        wait(lambda: len(watch.raw["episode"]) >= 2 and len(watch.raw["weights"]) >= 3, "episodes to replay")
        wait(lambda: watch.summaries.latest(), "a summary")
        s0 = watch.stats.require_latest("learner stats")
        beat0 = watch.beat("actor", ACTOR)
        assert beat0 is not None, "no heartbeat of the actor"
        assert s0.rejected_messages == 0 and beat0.rejected_messages == 0

        f = Flood(session)
        t0 = time.monotonic()
        flood(f, watch, w, wv, random.Random(6))
        flood_s = time.monotonic() - t0
        procs.assert_alive(names)
        exp = f.expect

        def counted() -> dict[str, Any] | None:
            s = watch.summaries.require_latest("summary")
            st = watch.stats.require_latest("learner stats")
            reasons = s["monitor"]["reject_reasons"]
            infer = watch.beat("infer", "infer-0")
            done = (
                st.rejected_messages == exp["learner", "experience"]
                and all(
                    reasons.get(k, 0) == exp["monitor", k] for k in ("episode", "stats", "heartbeat", "alive")
                )
                and reasons.get("preview", 0) > 0
                and infer is not None
                and infer.rejected_messages >= exp["infer", "obs"]
                and infer.dropped == exp["infer", "oversize"]
                and st.dropped_oversize == exp["learner", "oversize"]
                and s["monitor"]["drop_reasons"].get("oversize") == exp["monitor", "oversize"]
                and s["learner"]["rejected_messages"] == st.rejected_messages
            )
            return s if done else None

        try:
            s = wait(counted, "every refusal counted", timeout=120)
        except AssertionError:
            s, st = watch.summaries.require_latest("summary"), watch.stats.require_latest("learner stats")
            raise AssertionError(
                f"expected {dict(exp)}; learner {st.rejected_messages}, monitor {s['monitor']}, "
                f"infer {watch.beat('infer', 'infer-0')}\n{procs.logs()}"
            ) from None
        st = watch.stats.require_latest("learner stats")
        # Only the oversized were dropped (unread), every other bad message refused.
        assert st.dropped_messages == st.dropped_oversize == exp["learner", "oversize"]
        assert s["monitor"]["drop_reasons"] == {"oversize": exp["monitor", "oversize"], "queue full": 0}
        assert s["monitor"]["dropped_messages"] == exp["monitor", "oversize"]
        reasons = dict(s["monitor"]["reject_reasons"])
        assert reasons.get("preview", 0) <= f.sent["preview"]
        actor_beat = wait(
            lambda: (b := watch.beat("actor", ACTOR)) and b.rejected_messages > 0 and b, "actor refusals"
        )
        infer_beat = watch.beat("infer", "infer-0")
        assert infer_beat is not None, "no heartbeat of the inference service"
        n_weights_bad = f.sent["weights"]
        assert actor_beat.rejected_messages <= n_weights_bad
        assert exp["infer", "obs"] <= infer_beat.rejected_messages <= exp["infer", "obs"] + n_weights_bad
        assert s["rejected_by_role"]["learner"] == exp["learner", "experience"]
        assert s["rejected_by_role"]["monitor"] == sum(reasons.values())
        assert s["rejected_by_role"]["actor"] == actor_beat.rejected_messages

        # A fake weights queryable (no access rules on this router): a late actor asks every queryable,
        # refuses the fake's answers (counted) and starts with the learner's weights.
        fakes = [p for _, p in corpus("weights", wv, 3, random.Random(7))]

        def answer(query: zenoh.Query) -> None:
            for p in fakes:
                query.reply(keys.weights(RUN), p)

        fake = session.declare_queryable(keys.weights(RUN), answer)
        names.add("late")
        procs.start("late", "-m", "services.actor", *common, "--id", "late", "--seed", "7")
        started = wait(
            lambda: re.search(r"late: started with weights version (\d+)", procs.log("late")),
            "the late actor",
        )
        with watch.lock:
            assert int(started.group(1)) in watch.versions, procs.log("late")
        late = wait(
            lambda: (x := watch.beat("actor", "late")) and x.rejected_messages >= len(fakes) and x,
            "the late actor's refusals",
        )
        assert late.policy_version < 10**6
        fake.undeclare()
        names.discard("late")
        assert procs.stop("late") == 0, procs.log("late")
        f.sent["fake weights reply"] += len(fakes)

        # Training carries on, and the actor acts only with weights the learner published.
        u0, v0 = st.updates, st.policy_version
        wait(
            lambda: watch.stats.require_latest("learner stats").updates >= u0 + 10, "training after the flood"
        )
        b = wait(
            lambda: (x := watch.beat("actor", ACTOR)) and x.policy_version > v0 and x,
            "the actor on newer weights",
        )
        with watch.lock:
            published = dict(watch.versions)
        versions = {x.policy_version for x in watch.beats.values() if x.id == ACTOR and x.role == "actor"}
        assert versions <= {0, *published}, (
            f"the actor ran versions nobody published: {versions - set(published)}"
        )
        assert max(published) < 10**6 and b.policy_version in published

        # The replay holds exactly the valid sequences the actor sent: no flood message, no replay.
        names.discard("actor")
        assert procs.stop("actor") == 0, procs.log("actor")
        valid = watch.valid_sequences()

        def settled() -> schema.LearnerStats | None:
            x = watch.stats.require_latest("learner stats")
            stale = getattr(x, "stale_sequences", 0)
            return x if x.replay_size + stale == valid == watch.valid_sequences() else None

        try:
            final = wait_for(settled, "the replay to hold every valid sequence", 30, procs.logs)
        except AssertionError:
            x = watch.stats.require_latest("learner stats")
            raise AssertionError(
                f"replay {x.replay_size} (stale {getattr(x, 'stale_sequences', 0)}), valid {valid}"
            ) from None
        assert final.replay_size <= cfg.replay.capacity
        with watch.lock:
            episodes = list(watch.episodes.values())
        s_end = wait(
            lambda: (
                (x := watch.summaries.latest())
                and sum(x[m]["episodes"] + x[m]["aborted"] for m in ("train", "eval")) == len(episodes)
                and x
            ),
            "the summary to count every real episode once",
            timeout=20,
        )
        figures = {
            "messages_sent": sum(f.sent.values()),
            "sent_by_kind": dict(f.sent),
            "flood_seconds": round(flood_s, 1),
            "rejected_exactly_expected": {f"{r}:{k}": n for (r, k), n in exp.items()},
            "monitor_reject_reasons": reasons,
            "learner_rejected": st.rejected_messages,
            "actor_rejected": actor_beat.rejected_messages,
            "infer_rejected": infer_beat.rejected_messages,
            "summary_rejected_messages": s["rejected_messages"],
            "replay_size": final.replay_size,
            "valid_sequences_sent": valid,
            "updates_before_flood": s0.updates,
            "updates_at_end": final.updates,
            "policy_version_at_end": final.policy_version,
            "episodes_counted": len(episodes),
            "summary_episodes": sum(s_end[m]["episodes"] for m in ("train", "eval")),
        }
        for name in ("monitor", "learner", "infer", "router"):
            names.discard(name)
            assert procs.stop(name) == 0, procs.log(name)
        f.close()
    for k, v in figures.items():
        print(f"flood-figure {k}: {v}")
    if out := os.environ.get("NCPDOOM_FLOOD_FIGURES"):
        Path(out).write_text(json.dumps(figures, indent=2) + "\n")
    assert CHEAP  # every cheap mutation was in the corpus (see badwire.corpus)
