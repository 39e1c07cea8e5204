"""Byte limits: the bounded queues (common/wire/inbox.py), the limits derived from the config
(common/wire/limits.py), the maximum message size every session and the router configs set, and a real
router refusing a message over it while a large legitimate one goes through."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from processes import routed, wait_for

from common.config import load_config
from common.learning.learner import IngestQueue
from common.wire import codec, limits, schema
from common.wire.inbox import FULL, OVERSIZE, ByteQueue
from services import bus

REPO = Path(__file__).resolve().parents[2]
HEADS = ("ncp", "cfc", "lstm", "gru", "rnn", "rowwise")


def test_a_byte_queue_is_bounded_by_count_and_bytes_and_counts_each_drop_by_reason() -> None:
    q: ByteQueue[bytes] = ByteQueue(4, 100, limits={"big": 60, "none": 0}, default_limit=40)
    assert q.offer(b"a" * 30, 30, "x") and q.offer(b"b" * 30, 30, "x") and q.offer(b"c" * 30, 30, "x")
    assert len(q) == 3 and q.nbytes == 90 and q.ready.is_set()
    assert q.offer(b"d" * 30, 30, "x")  # 120 bytes would not fit: the oldest goes
    assert q.drops() == {OVERSIZE: 0, FULL: 1} and q.nbytes == 90
    assert not q.offer(b"e" * 41, 41, "x")  # over the default limit: dropped before anything is evicted
    assert not q.offer(b"", 1, "none")  # a kind that carries no payload
    assert q.offer(b"f" * 55, 55, "big")  # its own limit: evicts two
    assert q.drops() == {OVERSIZE: 2, FULL: 3} and q.dropped == 5
    assert q.drain() == [b"d" * 30, b"f" * 55] and q.nbytes == 0 and not q.ready.is_set()
    for i in range(6):
        q.offer(bytes([i]), 1)
    assert q.drain() == [bytes([i]) for i in (2, 3, 4, 5)] and q.peak_bytes == 90
    assert q.drops()[FULL] == 5


def test_drop_newest_keeps_what_is_queued_and_get_waits_for_a_producer_thread() -> None:
    q: ByteQueue[int] = ByteQueue(10, 50, drop="newest")
    assert q.get(0.01) is None
    for i in range(8):
        q.offer(i, 10)
    assert len(q) == 5 and q.drops()[FULL] == 3 and q.drain(2) == [0, 1]

    def later() -> None:
        time.sleep(0.1)
        q.offer(99, 10)

    q.drain()
    t = threading.Thread(target=later)
    t.start()
    assert q.get(5.0) == 99
    t.join()
    with pytest.raises(ValueError):
        ByteQueue(0, 10)


def test_a_kind_share_keeps_room_for_the_other_kinds_during_a_flood_of_one() -> None:
    q: ByteQueue[str] = ByteQueue(100, 1000, drop="newest", kind_share=0.5)
    for _ in range(20):
        q.offer("junk", 100, "episode")
    assert len(q) == 5 and q.drops()[FULL] == 15  # half the bytes at most
    assert q.offer("stats", 100, "stats") and q.offer("beat", 100, "heartbeat")
    q.drain()
    assert q.offer("junk", 100, "episode") and q.nbytes == 100
    with pytest.raises(ValueError):
        ByteQueue(10, 10, drop="oldest", kind_share=0.5)


def test_the_learner_ingest_queue_is_bounded_in_bytes_and_drops_oversized_unread() -> None:
    q = IngestQueue(100, max_bytes=1000, limit=400)
    assert not q.put(b"x" * 401)
    for _ in range(5):
        assert q.put(b"y" * 300)
    assert q.nbytes <= 1000 and len(q) == 3
    assert q.drops() == {OVERSIZE: 1, FULL: 2} and q.dropped == 3


def _weights_bytes(head: str, frame_size: int) -> int:
    from common.agent.models import build_model, state_dict_to_numpy

    cfg = load_config(overrides=[f"model.name={head}", f"env.frame_size={frame_size}"], environ={})
    model = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
    tensors = state_dict_to_numpy(model.state_dict())
    return len(codec.encode_weights(10**9, head, tensors, cfg.env.scenario))


def test_the_largest_real_weights_message_is_far_under_the_limit_every_session_allows() -> None:
    """Every head at the largest frame size the config allows (the CNN grows with it)."""
    sizes = {head: _weights_bytes(head, 256) for head in HEADS}
    print("weights-bytes at 256x256:", json.dumps(sizes))
    cfg = load_config(overrides=["env.frame_size=256"], environ={})
    assert max(sizes.values()) <= limits.largest_legitimate(cfg)["weights"] == codec.MAX_WEIGHTS_BYTES
    assert limits.session_max_message_bytes(cfg) >= limits.SESSION_MARGIN * max(sizes.values())


@pytest.mark.parametrize(("frame_size", "seq_len"), [(85, 10), (64, 40), (256, 30)])
def test_an_experience_message_of_the_most_sequences_an_actor_sends_fits_the_session(
    frame_size: int, seq_len: int
) -> None:
    from badwire import Geometry, Wire

    cfg = load_config(
        overrides=[f"env.frame_size={frame_size}", f"replay.seq_len={seq_len}", "replay.burn_in=1"],
        environ={},
    )
    w = Wire(Geometry(seq_len=seq_len, frame_size=frame_size, state_size=46))
    rng = np.random.default_rng(0)
    seqs = [w.sequence(rng) for _ in range(limits.MAX_SEND_SEQUENCES)]
    size = len(codec.encode_experience("a-0", seqs))
    assert size <= limits.experience_bytes(cfg, limits.MAX_SEND_SEQUENCES)
    assert size <= limits.kind_limits(cfg)["experience"]  # the decoder takes it
    session = limits.session_max_message_bytes(cfg)
    assert session >= limits.SESSION_MARGIN * size and session % limits.MIB == 0
    # The learner's queue holds two of the largest it accepts, and ingest_queue ordinary ones.
    queue = limits.ingest_queue_bytes(cfg, 46)
    assert queue >= 2 * limits.kind_limits(cfg, 46)["experience"]
    assert queue >= cfg.learn.ingest_queue * limits.experience_bytes(cfg, cfg.actor.send_sequences, 46)


def test_the_session_limit_follows_the_config_and_an_explicit_queue_size_wins() -> None:
    small = load_config(environ={})
    large = load_config(overrides=["env.frame_size=256", "replay.seq_len=30"], environ={})
    assert limits.session_max_message_bytes(small) == 80 * limits.MIB  # the weights bound dominates
    assert limits.session_max_message_bytes(large) > limits.session_max_message_bytes(small)
    set_ = load_config(
        overrides=["learn.ingest_queue_bytes=12345", "infer.queue_bytes=999", "monitor.inbox_bytes=2097152"],
        environ={},
    )
    assert limits.ingest_queue_bytes(set_) == 12345 and limits.infer_queue_bytes(set_) == 999
    # A legitimate JSON message (a stats message with every figure set) is far under what the default
    # monitor inbox allows each of its messages on average.
    stats = codec.encode_stats(
        schema.LearnerStats(
            updates=10**12, loss=1.5e10, mean_q=-1e10, policy_lag=1e9, device="cuda:0 (" + "x" * 100 + ")"
        )
    )
    cfg = load_config(environ={})
    assert len(stats) < 1024 and cfg.monitor.inbox_bytes >= cfg.monitor.inbox * 1.6 * 1024
    assert cfg.monitor.inbox_bytes >= 16 * codec.MAX_JSON_BYTES


def test_every_session_and_both_router_configs_set_the_derived_maximum_message_size() -> None:
    def rx(conf: zenoh.Config) -> int:
        return int(json.loads(conf.get_json("transport/link/rx/max_message_size")))

    deployed = limits.session_max_message_bytes(load_config(REPO / "deploy" / "ncpdoom.toml", environ={}))
    assert deployed < 2**30  # Zenoh's default, 1 GiB
    for path in ("deploy/zenoh.json5", "deploy/k8s/zenoh.json5"):
        assert rx(zenoh.Config.from_file(str(REPO / path))) == deployed, path
    assert (
        rx(bus.zenoh_config("client", ["tcp/127.0.0.1:7447"], []))
        == limits.default_session_max_message_bytes()
    )
    assert (
        rx(bus.zenoh_config("router", [], ["tcp/127.0.0.1:7447"], max_message_bytes=12 * 2**20)) == 12 * 2**20
    )


class Received:
    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.sizes.append(len(sample.payload))

    def wait(self, n: int, what: str) -> list[int]:
        wait_for(lambda: len(self.sizes) >= n, what, 60)
        time.sleep(0.5)  # anything else on its way
        with self.lock:
            return list(self.sizes)


def _through_router(tmp_path: Path, sizes: list[int], *router_args: str) -> list[int]:
    """Publish a message of each size (BLOCK) through a real router process; the sizes received."""
    with routed(tmp_path, *router_args) as (procs, endpoint):
        net = load_config(overrides=[f"net.connect={json.dumps([endpoint])}"], environ={}).net
        # The clients accept anything: only the router's limit is under test.
        with (
            bus.open_session(net, max_message_bytes=2**30) as rx,
            bus.open_session(net, max_message_bytes=2**30) as tx,
        ):
            got = Received()
            sub = rx.declare_subscriber("ncpdoom/limits/x", got)
            pub = bus.bulk_publisher(tx, "ncpdoom/limits/x")
            time.sleep(0.5)
            pub.put(b"first")
            got.wait(1, "the first message")
            for size in sizes:
                pub.put(bytes(size))
            pub.put(b"last")  # the link outlived whatever was refused
            wait_for(lambda: got.sizes and got.sizes[-1] == 4, "the last message", 120)
            sub.undeclare()
            pub.undeclare()
        assert procs.stop("router") == 0, procs.log("router")
    return got.sizes[1:-1]


@pytest.mark.timeout(300)
def test_the_router_refuses_a_message_over_its_limit_and_passes_the_largest_legitimate_ones(
    tmp_path: Path,
) -> None:
    limit = limits.default_session_max_message_bytes()
    weights = _weights_bytes("ncp", 85)
    legit = [
        weights,
        codec.MAX_WEIGHTS_BYTES,
        limits.largest_legitimate(load_config(environ={}))["experience"],
    ]
    over = [limit + 1, limit + 8 * limits.MIB]
    assert _through_router(tmp_path / "default", [*legit, *over, 1000]) == [*legit, 1000]


@pytest.mark.timeout(300)
def test_a_router_started_with_larger_frames_and_sequences_allows_larger_messages(tmp_path: Path) -> None:
    cfg = load_config(overrides=["env.frame_size=256", "replay.seq_len=20"], environ={})
    experience = limits.largest_legitimate(cfg)["experience"]
    assert experience > limits.default_session_max_message_bytes()  # refused by a default router
    got = _through_router(tmp_path, [experience], "--set", "env.frame_size=256", "--set", "replay.seq_len=20")
    assert got == [experience]


@pytest.mark.timeout(120)
def test_the_subscriber_callback_drops_oversized_unread_and_counts_a_full_queue(tmp_path: Path) -> None:
    """queue_samples on a real session behind a real router: a queue nobody drains holds what fits."""
    from services.runtime import ITEM_OVERHEAD, queue_samples, raw_payload

    q: ByteQueue[bytes] = ByteQueue(1000, 3 * 1_000_000, limits={"experience": 1_000_000})
    with routed(tmp_path) as (procs, endpoint):
        net = load_config(overrides=[f"net.connect={json.dumps([endpoint])}"], environ={}).net
        with bus.open_session(net) as rx, bus.open_session(net) as tx:
            sub = rx.declare_subscriber("ncpdoom/limits/e", queue_samples(q, "experience", raw_payload))
            pub = bus.bulk_publisher(tx, "ncpdoom/limits/e")
            time.sleep(0.5)
            for i in range(10):
                pub.put(bytes([i]) * 900_000)
                if i % 4 == 0:
                    pub.put(bytes(1_000_001))
            wait_for(lambda: q.dropped + len(q) == 13, "every message queued or dropped", 60)
            sub.undeclare()
            pub.undeclare()
        assert procs.stop("router") == 0, procs.log("router")
    assert q.drops() == {OVERSIZE: 3, FULL: 7}
    assert q.nbytes == 3 * (900_000 + ITEM_OVERHEAD) and q.peak_bytes <= q.max_bytes
    assert q.drain() == [bytes([i]) * 900_000 for i in (7, 8, 9)]  # the oldest were dropped
