"""The wire codec: round trips, and every malformed input - random, truncated, flipped, hostile,
of the wrong kind - becomes a WireError (never another exception, never a huge allocation)."""

from __future__ import annotations

import base64
import dataclasses
import importlib
import json
import logging
import random
import struct
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from badwire import Geometry, random_sequence

from common import wire
from common.sequences import Sequence
from common.wire import admission, codec, docs, schema
from common.wire.codec import WireError

T, F, S = 6, 16, 5
GEOM = {"seq_len": T, "frame_size": F, "state_size": S}


def make_seq(rng: np.random.Generator, real: int = T, version: int = 3) -> Sequence:
    return random_sequence(rng, Geometry(T, F, S), real, first=bool(real % 2), policy_version=version)


@pytest.fixture
def seqs() -> list[Sequence]:
    rng = np.random.default_rng(0)
    return [make_seq(rng), make_seq(rng, real=3, version=7)]


@pytest.fixture
def tensors() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {
        "cnn.0.weight": rng.standard_normal((10, 1, 3, 3)).astype(np.float32),
        "cnn.3.num_batches_tracked": np.array(12, np.int64),
        "head.mask": (rng.random((4, 4)) > 0.5).astype(np.float32),
    }


def episode(**kw: object) -> schema.EpisodeRecord:
    base = dict(
        actor="a0",
        episode=4,
        success=True,
        steps=21,
        tics=84,
        score=71.0,
        policy_version=9,
        mode="eval",
        noise_sigma=0.0,
        aborted=False,
        temperature=0.0,
        time=1.7e9,
    )
    base.update(kw)
    return schema.EpisodeRecord(**base)  # type: ignore[arg-type]


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ------------------------------------------------------------------------------------------ experience


def test_experience_round_trip(seqs: list[Sequence]) -> None:
    msg = codec.decode_experience(codec.encode_experience("actor-1", seqs), **GEOM)
    assert msg.actor_id == "actor-1" and msg.sent_time > 0 and len(msg.sequences) == 2
    for got, want in zip(msg.sequences, seqs):
        for name in ("obs", "actions", "rewards", "terminated", "truncated", "mask", "state"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
            assert a.flags.writeable
        assert got.first is want.first and got.policy_version == want.policy_version


def test_experience_with_other_geometry_is_refused(seqs: list[Sequence]) -> None:
    payload = codec.encode_experience("a", seqs)
    with pytest.raises(WireError, match="obs"):
        codec.decode_experience(payload, seq_len=T, frame_size=F + 1, state_size=S)
    with pytest.raises(WireError, match="state"):
        codec.decode_experience(payload, seq_len=T, frame_size=F, state_size=S + 1)


def test_encode_refuses_bad_input(seqs: list[Sequence]) -> None:
    with pytest.raises(ValueError):
        codec.encode_experience("a/b", seqs)
    with pytest.raises(ValueError):
        codec.encode_experience("a", [])


def _experience_obj(seqs: list[Sequence]) -> dict:
    return msgpack.unpackb(codec.encode_experience("a", seqs), raw=False)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda o: o.update(v=2), "schema version 2"),
        (lambda o: o.update(v=True), "schema version"),
        (lambda o: o.pop("v"), "schema version"),
        (lambda o: o.update(kind="weights"), "expected a 'experience' message"),
        (lambda o: o.pop("actor"), "missing field 'actor'"),
        (lambda o: o.update(actor="a/b"), "cannot be part"),
        (lambda o: o.update(time=float("nan")), "not finite"),
        (lambda o: o.update(sequences=[]), "sequences"),
        (lambda o: o.update(sequences="x"), "sequences"),
        (lambda o: o["sequences"].__setitem__(0, 5), "expected a map"),
        (lambda o: o["sequences"][0].pop("mask"), "missing field 'mask'"),
        (lambda o: o["sequences"][0].update(first=1), "expected a boolean"),
        (lambda o: o["sequences"][0].update(policy_version=-1), "outside"),
        (lambda o: o["sequences"][0].update(policy_version=1.5), "expected an integer"),
        (lambda o: o["sequences"][0]["obs"].update(dtype="object"), "dtype 'object'"),
        (lambda o: o["sequences"][0]["obs"].update(dtype="complex64"), "dtype"),
        (lambda o: o["sequences"][0]["obs"].update(shape=[2**31, 2**31, 2**31]), "needs"),
        (lambda o: o["sequences"][0]["obs"].update(shape=[-1, F, F]), "bad dimension"),
        (lambda o: o["sequences"][0]["obs"].update(shape=[1] * 9), "at most 8"),
        (lambda o: o["sequences"][0]["obs"].update(shape=[True, F, F]), "bad dimension"),
        (lambda o: o["sequences"][0]["obs"].update(data="text"), "must be bytes"),
        (lambda o: o["sequences"][0]["obs"].update(extra=1), "array map"),
        (lambda o: o["sequences"][0]["rewards"].update(data=np.full(T, np.nan, np.float32).tobytes()), "NaN"),
        (lambda o: o["sequences"][0]["mask"].update(data=bytes([2] * T)), "0 and 1"),
        (lambda o: o["sequences"][0]["actions"].update(data=bytes([7] * T)), "actions"),
        (lambda o: o["sequences"][0]["rewards"].update(dtype="float64"), "needs|dtype"),
    ],
)
def test_malformed_experience_is_a_wire_error(seqs: list[Sequence], mutate, match: str) -> None:
    obj = _experience_obj(seqs)
    mutate(obj)
    with pytest.raises(WireError, match=match):
        codec.decode_experience(pack(obj), **GEOM)


def test_hostile_container_headers_allocate_nothing() -> None:
    # An array32 header claiming 2**31 elements, a map32 claiming 2**31 pairs, a bin32 claiming 4 GB.
    for header in (
        b"\xdd" + struct.pack(">I", 2**31),
        b"\xdf" + struct.pack(">I", 2**31),
        b"\xc6" + struct.pack(">I", 2**32 - 1),
    ):
        with pytest.raises(WireError):
            codec.decode_experience(header + b"\x00" * 16, **GEOM)
        with pytest.raises(WireError):
            codec.decode_weights(header + b"\x00" * 16, model_name="ncp")


def test_ext_types_and_trailing_data_are_refused(seqs: list[Sequence]) -> None:
    ext = pack({"v": 1, "kind": "experience", "actor": msgpack.ExtType(5, b"abc")})
    with pytest.raises(WireError, match=r"extension|msgpack"):
        codec.decode_experience(ext, **GEOM)
    stamp = pack({"v": 1, "kind": "experience", "actor": msgpack.Timestamp(1, 2)})
    with pytest.raises(WireError):
        codec.decode_experience(stamp, **GEOM)
    with pytest.raises(WireError):
        codec.decode_experience(codec.encode_experience("a", seqs) + b"\x00", **GEOM)


def test_oversized_payload_is_refused_unread() -> None:
    limit = codec.experience_limit(T, F, S)
    with pytest.raises(WireError, match="exceeds"):
        codec.decode_experience(b"\x00" * (limit + 1), **GEOM)


def test_non_bytes_payloads() -> None:
    for payload in (None, "text", 12, [1, 2]):
        with pytest.raises(WireError):
            codec.decode_experience(payload, **GEOM)  # type: ignore[arg-type]
        with pytest.raises(WireError):
            codec.decode_episode(payload)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ fuzzing


def _decoders(seqs: list[Sequence], tensors: dict[str, np.ndarray]):
    return [
        (codec.encode_experience("a", seqs), lambda p: codec.decode_experience(p, **GEOM)),
        (codec.encode_weights(3, "ncp", tensors), lambda p: codec.decode_weights(p, model_name="ncp")),
        (codec.encode_episode(episode()), codec.decode_episode),
        (codec.encode_stats(schema.LearnerStats(updates=5, loss=0.1)), codec.decode_stats),
        (codec.encode_heartbeat(schema.Heartbeat("actor", "a0", env_steps=5)), codec.decode_heartbeat),
        (codec.encode_summary({"run": "r", "x": [1, 2]}), codec.decode_summary),
        (codec.encode_preview(preview(side=12)), codec.decode_preview),
    ]


def _only_wire_errors(decode, payload: bytes) -> bool:
    """True if the payload was refused; a decode that succeeds is fine, any other exception fails."""
    try:
        decode(payload)
    except WireError:
        return True
    return False


def test_random_bytes_are_wire_errors(seqs: list[Sequence], tensors: dict[str, np.ndarray]) -> None:
    rng = random.Random(0)
    for _, decode in _decoders(seqs, tensors):
        for _ in range(300):
            payload = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))
            assert _only_wire_errors(decode, payload)


def test_truncated_messages_are_wire_errors(seqs: list[Sequence], tensors: dict[str, np.ndarray]) -> None:
    for payload, decode in _decoders(seqs, tensors):
        cuts = sorted(
            {*range(0, min(len(payload), 64)), *range(0, len(payload), max(1, len(payload) // 200))}
        )
        for cut in cuts:
            assert _only_wire_errors(decode, payload[:cut]), cut


def test_flipped_bytes_never_escape_as_other_errors(
    seqs: list[Sequence], tensors: dict[str, np.ndarray]
) -> None:
    rng = random.Random(1)
    for i, (payload, decode) in enumerate(_decoders(seqs, tensors)):
        refused = 0
        for _ in range(400):
            data = bytearray(payload)
            pos = rng.randrange(len(data)) if i else rng.randrange(min(len(data), 400))  # experience: headers
            data[pos] ^= 1 << rng.randrange(8)
            refused += _only_wire_errors(decode, bytes(data))
        assert refused > 0


def test_weights_bit_flips_in_tensor_bytes_are_caught_by_the_digest(tensors: dict[str, np.ndarray]) -> None:
    payload = codec.encode_weights(3, "ncp", tensors)
    raw = tensors["cnn.0.weight"].tobytes()
    start = payload.index(raw[:32])
    rng = random.Random(2)
    for _ in range(100):
        data = bytearray(payload)
        data[start + rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        with pytest.raises(WireError):
            codec.decode_weights(bytes(data), model_name="ncp")


def test_wrong_kind_messages_are_wire_errors(seqs: list[Sequence], tensors: dict[str, np.ndarray]) -> None:
    decoders = _decoders(seqs, tensors)
    for i, (payload, _) in enumerate(decoders):
        for j, (_, decode) in enumerate(decoders):
            if i != j:
                with pytest.raises(WireError):
                    decode(payload)


# ------------------------------------------------------------------------------------------ weights


def test_weights_round_trip(tensors: dict[str, np.ndarray]) -> None:
    msg = codec.decode_weights(
        codec.encode_weights(42, "ncp", tensors), model_name="ncp", expected=codec.tensor_spec(tensors)
    )
    assert msg.version == 42 and msg.model_name == "ncp" and msg.digest == codec.weights_digest(tensors)
    assert set(msg.tensors) == set(tensors)
    for k, v in tensors.items():
        assert msg.tensors[k].dtype == v.dtype and np.array_equal(msg.tensors[k], v)
    assert msg.tensors["cnn.3.num_batches_tracked"].shape == ()


def test_digest_is_canonical(tensors: dict[str, np.ndarray]) -> None:
    reordered = dict(reversed(list(tensors.items())))
    assert codec.weights_digest(reordered) == codec.weights_digest(tensors)
    big_endian = {k: v.astype(v.dtype.newbyteorder(">")) for k, v in tensors.items()}
    assert codec.weights_digest(big_endian) == codec.weights_digest(tensors)
    changed = dict(tensors, **{"head.mask": tensors["head.mask"].reshape(2, 8)})
    assert codec.weights_digest(changed) != codec.weights_digest(tensors)


def test_weights_checks(tensors: dict[str, np.ndarray]) -> None:
    payload = codec.encode_weights(1, "ncp", tensors)
    spec = codec.tensor_spec(tensors)
    with pytest.raises(WireError, match="this process runs 'gru'"):
        codec.decode_weights(payload, model_name="gru")
    with pytest.raises(WireError, match="missing tensors"):
        codec.decode_weights(payload, model_name="ncp", expected={**spec, "extra": ((1,), "float32")})
    with pytest.raises(WireError, match="expected float64"):
        codec.decode_weights(payload, model_name="ncp", expected={**spec, "head.mask": ((4, 4), "float64")})
    with pytest.raises(WireError, match=r"expected float32\[16\]"):
        codec.decode_weights(payload, model_name="ncp", expected={**spec, "head.mask": ((16,), "float32")})
    nan = dict(tensors, **{"head.mask": np.full((4, 4), np.nan, np.float32)})
    with pytest.raises(WireError, match="NaN"):
        codec.decode_weights(codec.encode_weights(1, "ncp", nan), model_name="ncp")
    obj = msgpack.unpackb(payload, raw=False)
    obj["digest"] = "0" * 64
    with pytest.raises(WireError, match="digest"):
        codec.decode_weights(pack(obj), model_name="ncp")
    with pytest.raises(WireError, match="exceeds"):
        codec.decode_weights(payload, model_name="ncp", max_bytes=100)


# ------------------------------------------------------------------------------------------ JSON


def test_json_records_round_trip() -> None:
    cases: list[tuple[Any, Callable[[Any], bytes], Callable[[bytes], Any]]] = [
        (episode(), codec.encode_episode, codec.decode_episode),
        (
            episode(mode="train", aborted=True, success=False, score=-300.0),
            codec.encode_episode,
            codec.decode_episode,
        ),
        (
            schema.LearnerStats(updates=10, loss=0.25, mean_q=0.4, policy_lag=1.5),
            codec.encode_stats,
            codec.decode_stats,
        ),
        (
            schema.Heartbeat("actor", "a0", env_steps=100, steps_per_s=33.0),
            codec.encode_heartbeat,
            codec.decode_heartbeat,
        ),
    ]
    for record, enc, dec in cases:
        payload = enc(record)
        body = json.loads(payload)
        assert body["v"] == schema.SCHEMA_VERSION and body["kind"] in ("episode", "stats", "heartbeat")
        assert dec(payload) == record


def test_numpy_scalars_encode_as_plain_json() -> None:
    rec = episode(steps=np.int64(5), score=np.float32(2.5), success=np.bool_(True))
    assert codec.decode_episode(codec.encode_episode(rec)).steps == 5


def test_nan_in_optional_stats_travels_as_null_elsewhere_it_raises() -> None:
    stats = codec.decode_stats(
        codec.encode_stats(schema.LearnerStats(loss=float("nan"), mean_q=float("inf")))
    )
    assert stats.loss is None and stats.mean_q is None
    with pytest.raises(ValueError):
        codec.encode_episode(episode(score=float("nan")))
    with pytest.raises(ValueError):
        codec.encode_episode(episode(mode="test"))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"v": 0}, "schema version"),
        ({"kind": "stats"}, "expected a 'episode'"),
        # the model's own words (common/wire/schema.py, msgspec), naming the field
        ({"steps": True}, r"Expected `int`, got `bool` - at `\$.steps`"),
        ({"steps": -1}, r"Expected `int` >= 0 - at `\$.steps`"),
        ({"steps": 2**70}, r"Expected `int` <= 9223372036854775807"),
        ({"steps": 1.5}, r"Expected `int`, got `float`"),
        ({"success": 1}, r"Expected `bool`, got `int`"),
        ({"score": "71"}, r"Expected `float`, got `str`"),
        ({"mode": "test"}, "Invalid enum value 'test' - at `\\$.mode`"),
        ({"actor": "a b"}, "matching regex"),
        ({"actor": "a\n"}, "matching regex"),  # "$" would match before the newline; the pattern ends in \Z
        ({"actor": None}, r"Expected `str`, got `null` - at `\$.actor`"),
        ({"v": True}, "non-integer schema version"),
    ],
)
def test_malformed_episode_fields(change: dict, match: str) -> None:
    body = json.loads(codec.encode_episode(episode()))
    body.update(change)
    with pytest.raises(WireError, match=match):
        codec.decode_episode(json.dumps(body).encode())


def test_malformed_json_payloads() -> None:
    good = json.loads(codec.encode_episode(episode()))
    for payload in (
        b"",
        b"\xff\xfe",
        b"[1, 2]",
        b'"text"',
        b'{"v": 1, "kind": "episode"}',
        json.dumps({**good, "score": "NaN"}).replace('"NaN"', "NaN").encode(),
        json.dumps({k: v for k, v in good.items() if k != "tics"}).encode(),
        json.dumps({**good, "score": 0.5}).replace("0.5", "1e999").encode(),
        b"[" * 100_000,
        b" " * (codec.MAX_JSON_BYTES + 1),
    ):
        with pytest.raises(WireError):
            codec.decode_episode(payload)


def test_unknown_extra_fields_are_ignored() -> None:
    body = {**json.loads(codec.encode_episode(episode())), "future_field": 1}
    assert codec.decode_episode(json.dumps(body).encode()) == episode()


def test_summary_round_trip_and_nan() -> None:
    summary = {"run": "r", "eval": {"mean_score": float("nan"), "episodes": 0}, "xs": (1.0, float("inf"))}
    got = codec.decode_summary(codec.encode_summary(summary))
    assert got == {"run": "r", "eval": {"mean_score": None, "episodes": 0}, "xs": [1.0, None]}


# ------------------------------------------------------------------------------------------ rejects


def test_reject_counter_counts_and_rate_limits_its_log(caplog: pytest.LogCaptureFixture) -> None:
    counter = admission.RejectCounter(logging.getLogger("test.rejects"), log_every_s=60.0)

    def reject_500() -> None:
        for _ in range(500):
            counter.reject("episode", WireError("bad"))

    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        threads = [threading.Thread(target=reject_500) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        counter.reject("stats", "oops")
    assert counter.total == 2001 and counter.counts() == {"episode": 2000, "stats": 1}
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "episode" in lines[0] and "bad" in lines[0]


# ------------------------------------------------------------------------------------------ preview


def preview(side: int = 85, **change) -> codec.Preview:
    frame = (np.arange(side * side) % 251).astype(np.uint8).reshape(side, side)
    values = dict(actor="a0", frame=frame, action=2, q=(0.1, -0.5, 0.9), mode="eval", env=1, policy_version=7)
    return codec.Preview(**{**values, **change, "time": 1000.0})


def test_preview_round_trip() -> None:
    sent = preview()
    payload = codec.encode_preview(sent)
    assert len(payload) < 8 * 1024  # an 85x85 frame, raw: about 7 KB
    got = codec.decode_preview(payload, frame_size=85)
    assert np.array_equal(got.frame, sent.frame) and got.frame.dtype == np.uint8
    fields = (got.actor, got.action, got.q, got.mode, got.env, got.policy_version, got.time)
    assert fields == ("a0", 2, (0.1, -0.5, 0.9), "eval", 1, 7, 1000.0)
    nan_q = codec.decode_preview(codec.encode_preview(preview(q=(float("nan"), 0.0, 1.0))))
    assert nan_q.q == (None, 0.0, 1.0)  # a diverged network's Q travels as null


@pytest.mark.parametrize(
    "change, match",
    [
        ({"frame": np.zeros((85, 85), np.float32)}, "uint8"),
        ({"frame": np.zeros((3, 85, 85), np.uint8)}, "uint8"),
        ({"action": 3}, "action"),
        ({"q": ()}, "action"),
        ({"mode": "greedy"}, "mode"),
        ({"actor": "a/b"}, "Zenoh key"),
    ],
)
def test_encode_preview_refuses_a_producers_bug(change: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        codec.encode_preview(preview(**change))


def _repack(payload: bytes, **change) -> bytes:
    return msgpack.packb({**msgpack.unpackb(payload), **change}, use_bin_type=True)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"action": 3}, "preview.action"),
        ({"action": -1}, "preview.action"),
        ({"q": []}, "preview.q"),
        ({"q": [0.0] * 17}, "preview.q"),
        ({"q": [0.0, "x", 1.0]}, r"preview.q\[1\]"),
        ({"mode": "greedy"}, "preview.mode"),
        ({"actor": "a*"}, "Zenoh key"),
        ({"env": True}, "preview.env"),
        ({"v": 2}, "schema version"),
        ({"frame": {"dtype": "uint8", "shape": [85, 85], "data": b"x"}}, "needs 7225 bytes"),
        ({"frame": {"dtype": "float32", "shape": [2, 2], "data": bytes(16)}}, "expected uint8"),
        ({"frame": {"dtype": "uint8", "shape": [2, 2, 2], "data": bytes(8)}}, "expected uint8"),
        ({"frame": {"dtype": "uint8", "shape": [1, 1000], "data": bytes(1000)}}, "expected uint8"),
    ],
)
def test_malformed_previews_are_wire_errors(change: dict, match: str) -> None:
    with pytest.raises(WireError, match=match):
        codec.decode_preview(_repack(codec.encode_preview(preview()), **change))


def test_preview_of_another_geometry_or_oversized_is_refused() -> None:
    with pytest.raises(WireError, match="this run's frames are 64x64"):
        codec.decode_preview(codec.encode_preview(preview()), frame_size=64)
    with pytest.raises(WireError, match="exceeds the limit"):
        codec.decode_preview(bytes(codec.MAX_PREVIEW_BYTES + 1))


def test_weights_carry_their_epoch_and_a_bad_one_is_refused() -> None:
    tensors = {"w": np.ones((2, 2), np.float32)}
    assert codec.decode_weights(
        codec.encode_weights(1, "ncp", tensors, epoch="0f" * 16), model_name="ncp"
    ).epoch == ("0f" * 16)
    obj = msgpack.unpackb(codec.encode_weights(1, "ncp", tensors))
    del obj["epoch"]  # a learner from before epochs
    assert codec.decode_weights(msgpack.packb(obj), model_name="ncp").epoch == ""
    for bad in ("XYZ", "a" * 65, 7, None, "ab\n"):
        obj["epoch"] = bad
        with pytest.raises(codec.WireError, match="epoch"):
            codec.decode_weights(msgpack.packb(obj), model_name="ncp")
    with pytest.raises(ValueError, match="epoch"):
        codec.encode_weights(1, "ncp", tensors, epoch="not hex")


# ----------------------------------------------------------------------------------------- one declaration

# One message of every msgpack kind as the codec wrote it (geometry T=3, H=W=4, S=2, sent at
# 1700000000.25): the bytes on the wire stay these, and they still decode.
FROZEN = {
    "experience": (
        "eNprW1jGuCQ7My9lVWpFQWpRZmpecurSxOSS/KLFiboGS0oyc1NPO94M+eMgwMCwojg5NS+xKDN/aVJicWbyyuLUwlKQ+uJJ"
        "nYvzk4qbl6aUVBakLi3NzCuxWFqckViQOpmFhWVJSmJJ4hGHbq+nH1c6si2YmqW2fs/Z9U+TfnJNiQ+bfMxJPevqat3llq6B"
        "5nwzN133MVH/5XHdaOH9gjULX6oJRjLeZftU389mc2k50FGZ+XnYbJnIDLGDmYGJYXlRanliUQpM2fK0nPzEEmMjVIU8U878"
        "snu6c5td7uPrtqtKUotyM/MSS1JToJqWJOXn56AbzcCwsqSoNC+ZsLoluYnF2XiUMDIyLi0uAZqD3Y1MEGUc6sZ5+1sXvt+z"
        "NC2zqLjk8LqC/JzM5Mr4stSiYmA4MBMR5Mennirv7VCcupBhU2+2cnaTh/TNf8m8h89ZP3l9aru+6+YgZff5eZW+4cx1On9f"
        "Powq76yQM1dcGn7j6XJmzdzTjbeJCXJGBiKDPLpZwe5ylv0+YAA1EBnkjFQMcgZigvz4c879b1e47YUE+SG0IGcFAFvwYpc="
    ),
    "weights": (
        "eNp9yz9OwzAUgPHwZ4AFGBgYOQFKnBJbSIhyAhYu8PL80li0dhRbrUBCQjBUiAUxs1SNG05BBth6gogLcADYGBjCzPfNv/vZ"
        "eKW6UFrWE1KD3Nl6TKVVRm/6kZE0nGssXiyShlIZn4JV6KkwmLf7Yfb/C6kGZF3bR4GccwizmEkpMBIoIwmCokhQgiHxjIeJ"
        "SJEzliZZesgFpDxkrAcxE3GClVMjWp625z/9nSCoHWlrSns7h4PJnZfusqA6GxpwMfM2h4KeVtcqCQ7e9x62Po+vP96a3eev"
        "16Obq+Z7+6yZLqcnM/0HvdIu6XXssUMb60HXL8tQbDI="
    ),
    "preview": (
        "eNrrWljGuCQ7My9leUFRallmavnSxOSS/KLFiboGi1PzypiW5OanpC5JLUvMWQaUyMzPY1xYOPm0/QMGMDhwev8HCGtdQX5O"
        "ZnJlfFlqUTFQFfuSkszc1NOON0P+OCgwMCxNK0rMTW1emlJSWZC6tDQzr8RiaXFGYkHqJBaWJSmJJYlHBJSeT9zR8G5mnD2v"
        "Qa3+ri8MAO8PP0I="
    ),
    "obs": (
        "eNrrWVjGuCQ7My9lcX5S8dLE5JL8osWJugZLgSKpFYyr8kpz48GCxUxLiktSCzRAypqXppRUFqQuLc3MK7FYWpyRWJA6iYVl"
        "SUpiSeIRgUwr8Xm8THVXnnY/X/n6UJf60qLU4tSSQ8uKUssTi1JO77/AAAarSlKLcjPzEktSUw6tLCkqzUsGMQ8vyc1PSV1a"
        "UpSYmQcAOP1DVw=="
    ),
    "action": (
        "eNprX1jGuCQ7My9lWWJySWZ+3lIglV+0OFHXYElxSWqBBlSYaV1Bfk5mcmV8WWpRMZDPubokNbcgtSixpLQo9bT9AwYwAAAEnB7K"
    ),
}
FROZEN_GEOM = {"seq_len": 3, "frame_size": 4, "state_size": 2}
FROZEN_TIME = 1700000000.25


def _frozen(kind: str) -> bytes:
    return zlib.decompress(base64.b64decode(FROZEN[kind]))


def _reencode(kind: str, payload: bytes) -> bytes:
    """Decode a frozen message and encode what came out again."""
    if kind == "experience":
        m = codec.decode_experience(payload, **FROZEN_GEOM)
        return codec.encode_experience(m.actor_id, m.sequences, m.scenario)
    if kind == "weights":
        w = codec.decode_weights(payload, model_name="ncp")
        return codec.encode_weights(w.version, w.model_name, w.tensors, w.scenario, w.epoch)
    if kind == "preview":
        return codec.encode_preview(codec.decode_preview(payload, frame_size=4))
    if kind == "obs":
        return codec.encode_obs(codec.decode_obs(payload, 4))
    return codec.encode_action(codec.decode_action(payload))


@pytest.mark.parametrize("kind", sorted(FROZEN))
def test_the_bytes_on_the_wire_are_unchanged(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(time, "time", lambda: FROZEN_TIME)
    payload = _frozen(kind)
    assert _reencode(kind, payload) == payload


def _sample(kind: str) -> tuple[bytes, dict[str, int]]:
    """A real message of ``kind`` from the codec, and the sizes (schema.DIMS) of its geometry."""
    sizes = {"T": T, "H": F, "W": F, "S": S, "A": 3}
    rng = np.random.default_rng(5)
    if kind == "experience":
        return codec.encode_experience("a0", [make_seq(rng), make_seq(rng, real=2)]), sizes
    if kind == "weights":
        return codec.encode_weights(4, "ncp", {"w": np.ones((2, 2), np.float32)}, epoch="ab"), sizes
    if kind == "preview":
        frame = rng.integers(0, 256, (F, F), dtype=np.uint8)
        return codec.encode_preview(codec.Preview("a0", frame, 1, (0.0, 1.0), "train")), sizes | {"Q": 2}
    if kind == "obs":
        frame = rng.integers(0, 256, (F, F), dtype=np.uint8)
        return codec.encode_obs(codec.ObsMsg("a0", 0, 2, 9, frame, False, 1.0, True, False, "eval")), sizes
    return codec.encode_action(codec.ActionMsg("a0", 9, 2, 4, 0.5)), sizes


_PY_TYPES: dict[str, type | tuple[type, ...]] = {
    "name": str,
    "int": int,
    "float": float,
    "bool": bool,
    "mode": str,
    "str": str,
    "hex": str,
    "floats": list,
    "sequences": list,
    "arrays": dict,
}


def _check_map(obj: dict[str, Any], message: schema.Binary, sizes: dict[str, int], where: str) -> None:
    """``obj`` (as msgpack decodes it) holds exactly the declared fields, in order, of the declared types,
    within the declared bounds, and each array of the declared dtype and shape."""
    assert list(obj) == list(message.names), f"{where}: fields {list(obj)}, declared {message.names}"
    for f in message.fields:
        value: Any = obj[f.name]
        if isinstance(f, schema.Array):
            assert value["dtype"] == f.dtype, f"{where}.{f.name}: {value['dtype']}, declared {f.dtype}"
            assert tuple(value["shape"]) == f.shape_for(sizes), f"{where}.{f.name}: shape {value['shape']}"
            continue
        assert isinstance(obj[f.name], _PY_TYPES[f.type]), f"{where}.{f.name}: {value!r} is not a {f.type}"
        if f.type == "int":
            lo = 0 if f.lo is None else schema.dim(f.lo, sizes)
            hi = 2**63 - 1 if f.hi is None else schema.dim(f.hi, sizes)
            assert lo <= value <= hi, f"{where}.{f.name}: {value} outside [{lo}, {hi}]"
        if f.items is not None:
            for i, item in enumerate(value):
                _check_map(item, f.items, sizes, f"{where}.{f.name}[{i}]")


@pytest.mark.parametrize("message", schema.BINARY_MESSAGES, ids=lambda m: m.kind)
def test_the_codec_writes_what_is_declared(message: schema.Binary) -> None:
    payload, sizes = _sample(message.kind)
    obj = msgpack.unpackb(payload, raw=False)
    assert (obj.pop("v"), obj.pop("kind")) == (schema.SCHEMA_VERSION, message.kind)
    _check_map(obj, message, sizes, message.kind)
    assert msgpack.unpackb(_frozen(message.kind), raw=False).keys() == {"v", "kind", *message.names}


@pytest.mark.parametrize("message", schema.BINARY_MESSAGES, ids=lambda m: m.kind)
def test_a_field_added_within_the_version_may_be_missing_and_no_other(message: schema.Binary) -> None:
    payload, _ = _sample(message.kind)
    obj = msgpack.unpackb(payload, raw=False)
    decode = {
        "experience": lambda p: codec.decode_experience(p, **GEOM),
        "weights": lambda p: codec.decode_weights(p, model_name="ncp"),
        "preview": lambda p: codec.decode_preview(p, frame_size=F),
        "obs": lambda p: codec.decode_obs(p, F),
        "action": lambda p: codec.decode_action(p),
    }[message.kind]
    decode(
        pack(
            {
                k: v
                for k, v in obj.items()
                if k not in {f.name for f in message.fields if getattr(f, "added", False)}
            }
        )
    )
    for f in message.fields:
        if not getattr(f, "added", False):
            with pytest.raises(WireError, match=f"missing field '{f.name}'"):
                decode(pack({k: v for k, v in obj.items() if k != f.name}))


def test_a_sequence_is_the_declared_map_and_validate_checks_the_declaration(seqs: list[Sequence]) -> None:
    assert tuple(f.name for f in dataclasses.fields(Sequence)) == schema.SEQUENCE.names
    sizes = {"T": T, "H": F, "W": F, "S": S}
    good = seqs[0]
    good.validate(T, F, S)
    for spec in schema.SEQUENCE.arrays:
        value = getattr(good, spec.name)
        assert (value.dtype.name, value.shape) == (spec.dtype, spec.shape_for(sizes))
        other = "float64" if spec.dtype != "float64" else "float32"
        with pytest.raises(ValueError, match=f"{spec.name}: expected dtype {spec.dtype}"):
            dataclasses.replace(good, **{spec.name: value.astype(other)}).validate(T, F, S)
        longer = np.concatenate([value, value[:1]])
        with pytest.raises(ValueError, match=f"{spec.name}: expected shape"):
            dataclasses.replace(good, **{spec.name: longer}).validate(T, F, S)  # type: ignore[arg-type]
    limit = codec.experience_limit(T, F, S, sequences=1)
    assert limit - 64 * 1024 - 1024 == sum(getattr(good, a.name).nbytes for a in schema.SEQUENCE.arrays)


def test_the_docs_name_every_declared_field() -> None:
    text = (Path(__file__).resolve().parents[2] / "docs" / "keys.md").read_text()
    for message in schema.BINARY_MESSAGES:
        section = text.split(f"<!-- messages:{message.kind} -->")[1].split(
            f"<!-- /messages:{message.kind} -->"
        )[0]
        inner = [(f.items, ".") for f in message.fields if isinstance(f, schema.Scalar) and f.items]
        for fields, prefix in [(message, ""), *inner]:
            for f in fields.fields:
                text_type = docs.array_text(f) if isinstance(f, schema.Array) else docs.scalar_text(f)
                assert f"| `{prefix}{f.name}` | {text_type} |" in section, f"{message.kind}.{f.name}"


def test_no_name_has_two_homes() -> None:
    for name in ("EpisodeRecord", "Heartbeat", "LearnerStats", "Pace", "Summary", "SCHEMA_VERSION"):
        assert not hasattr(codec, name), f"codec.{name}: its home is common.wire.schema"
    for name in ("RejectCounter", "ReplayFilter"):
        assert not hasattr(codec, name), f"codec.{name}: its home is common.wire.admission"


@pytest.mark.parametrize("name", sorted(wire.MOVED))
def test_every_moved_name_resolves_to_its_home_with_a_warning(name: str) -> None:
    module, _, attribute = wire.MOVED[name].partition(":")
    home = getattr(importlib.import_module(module), attribute)
    with pytest.warns(DeprecationWarning, match=f"common.wire.{name} is now {module}.{attribute}"):
        assert getattr(wire, name) is home


def test_the_step_codec_module_names_its_new_home() -> None:
    with pytest.raises(ModuleNotFoundError, match=r"common\.wire\.codec"):
        importlib.import_module("common.wire.stepcodec")
