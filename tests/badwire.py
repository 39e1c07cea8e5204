"""Malformed messages of every kind, for the property tests (test_fuzz.py) and the live flood (test_flood.py).

:class:`Wire` makes a valid message of each kind for one geometry and decodes as the receiving service
does. :func:`mutate` turns a valid message into one that must be refused, by one of :data:`MUTATIONS`:
random bytes, truncations, trailing junk, a wrong or missing schema version or kind, missing fields,
values of the wrong type, NaN and infinity, negative or absurd integers, absurdly long strings and
lists, oversized payloads, wrong dtypes and shapes (absurd ones included), arrays whose bytes do not
match their shape, msgpack extension types, and, per kind, wrong digests, tampered or non-finite
tensors, foreign models, out-of-range actions, bad names. Every mutation is chosen so that the message
is malformed for any receiver (never just unusual), so "refused" can be asserted, not hoped for.
"""

from __future__ import annotations

import copy
import json
import math
import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from common.sequences import Sequence
from common.wire import codec, schema

KINDS = ("experience", "weights", "episode", "stats", "heartbeat", "summary", "preview", "obs", "action")
BINARY = frozenset({"experience", "weights", "preview", "obs", "action"})  # msgpack; the others JSON
LIMITS = {
    "weights": codec.MAX_WEIGHTS_BYTES,
    "preview": codec.MAX_PREVIEW_BYTES,
    "obs": codec.MAX_STEP_BYTES,
    "action": 4096,
    "episode": codec.MAX_JSON_BYTES,
    "stats": codec.MAX_JSON_BYTES,
    "heartbeat": codec.MAX_JSON_BYTES,
    "summary": codec.MAX_JSON_BYTES,
}
ALLOWED = sorted(codec.DTYPES)
JUNK_DTYPES = [
    "object",
    "O",
    "complex64",
    "complex128",
    "float128",
    "<U8",
    "S4",
    "V8",
    "",
    "uint8 ",
    "int128",
]
SAME_SIZE = {
    1: ["uint8", "int8", "bool"],
    2: ["uint16", "int16", "float16"],
    4: ["uint32", "int32", "float32"],
}
SAME_SIZE[8] = ["int64", "float64"]
Path = tuple[Any, ...]


@dataclass(frozen=True)
class Geometry:
    seq_len: int = 6
    frame_size: int = 16
    state_size: int = 5
    model: str = "ncp"
    num_actions: int = 3


def random_sequence(
    rng: np.random.Generator,
    geom: Geometry,
    real: int | None = None,
    first: bool | None = None,
    policy_version: int | None = None,
) -> Sequence:
    """A valid sequence of ``geom`` with random content: its first ``real`` steps (all by default) real,
    the last of them terminal when fewer; ``first`` and ``policy_version`` drawn too unless given."""
    t, f = geom.seq_len, geom.frame_size
    real = t if real is None else real
    mask = np.arange(t) < real
    terminated = np.zeros(t, bool)
    if real < t:
        terminated[real - 1] = True
    return Sequence(
        obs=rng.integers(0, 256, (t + 1, f, f), dtype=np.uint8),
        actions=(rng.integers(0, geom.num_actions, t) * mask).astype(np.uint8),
        rewards=(rng.standard_normal(t) * mask).astype(np.float32),
        terminated=terminated,
        truncated=np.zeros(t, bool),
        mask=mask,
        state=rng.standard_normal(geom.state_size).astype(np.float32),
        first=bool(rng.integers(2)) if first is None else first,
        policy_version=int(rng.integers(0, 50)) if policy_version is None else policy_version,
    )


def small_tensors(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "cnn.0.weight": rng.standard_normal((4, 1, 3, 3)).astype(np.float32),
        "cnn.1.num_batches_tracked": np.array(12, np.int64),
        "head.mask": (rng.random((3, 3)) > 0.5).astype(np.float32),
    }


class Wire:
    """Valid messages of one geometry, and each kind decoded as its receiving service decodes it."""

    def __init__(
        self,
        geom: Geometry = Geometry(),
        tensors: dict[str, np.ndarray] | None = None,
        actor: str = "fuzz-0",
        expected: codec.TensorSpec | None = None,
        version_base: int = 0,
    ) -> None:
        self.geom = geom
        self.version_base = version_base  # weights versions made are version_base + 1..99
        self.actor = actor
        self.tensors = tensors if tensors is not None else small_tensors(np.random.default_rng(1))
        self.expected = expected if expected is not None else codec.tensor_spec(self.tensors)

    # -- valid messages --------------------------------------------------------------------------

    def sequence(self, rng: np.random.Generator, real: int | None = None) -> Sequence:
        return random_sequence(rng, self.geom, real)

    def valid(self, kind: str, rng: np.random.Generator) -> bytes:
        g, a = self.geom, self.actor
        if kind == "experience":
            n = int(rng.integers(1, 3))
            return codec.encode_experience(
                a, [self.sequence(rng, int(rng.integers(1, g.seq_len + 1))) for _ in range(n)]
            )
        if kind == "weights":
            return codec.encode_weights(self.version_base + int(rng.integers(1, 100)), g.model, self.tensors)
        if kind == "episode":
            rec = schema.EpisodeRecord(
                a, int(rng.integers(100)), True, 21, 84, 71.5, 9, "eval", 10.0, False, 0.5, 1.7e9
            )
            return codec.encode_episode(rec)
        if kind == "stats":
            return codec.encode_stats(
                schema.LearnerStats(updates=5, updates_per_s=2.5, loss=0.1, replay_size=9, time=1.7e9)
            )
        if kind == "heartbeat":
            return codec.encode_heartbeat(
                schema.Heartbeat("actor", a, 1.7e9, env_steps=5, steps_per_s=1.5, episodes=1)
            )
        if kind == "summary":
            return codec.encode_summary({"run": "fuzz", "env_steps": 7, "eval": {"mean_score": 12.5}})
        if kind == "preview":
            frame = rng.integers(0, 256, (g.frame_size, g.frame_size), dtype=np.uint8)
            p = codec.Preview(a, frame, 1, (0.1, -0.5, 0.25), "eval", env=1, policy_version=7, time=1.0e9)
            return codec.encode_preview(p)
        if kind == "obs":
            frame = rng.integers(0, 256, (g.frame_size, g.frame_size), dtype=np.uint8)
            m = codec.ObsMsg(a, 1, 2, 40, frame, False, -0.01, False, False, "train")
            return codec.encode_obs(m)
        if kind == "action":
            return codec.encode_action(codec.ActionMsg(a, 40, 2, 9, 0.5))
        raise ValueError(kind)

    # -- decoding as the services do -------------------------------------------------------------

    def decoder(self, kind: str) -> Callable[[bytes], Any]:
        g = self.geom
        return {
            "experience": lambda p: codec.decode_experience(
                p, seq_len=g.seq_len, frame_size=g.frame_size, state_size=g.state_size
            ),
            "weights": lambda p: codec.decode_weights(p, model_name=g.model, expected=self.expected),
            "episode": codec.decode_episode,
            "stats": codec.decode_stats,
            "heartbeat": codec.decode_heartbeat,
            "summary": codec.decode_summary,
            "preview": lambda p: codec.decode_preview(p, frame_size=g.frame_size),
            "obs": lambda p: codec.decode_obs(p, g.frame_size),
            "action": lambda p: codec.decode_action(p, g.num_actions),
        }[kind]

    def refused(self, kind: str, payload: object) -> bool:
        """True if the decoder raised WireError, False if it accepted; any other exception propagates."""
        try:
            self.decoder(kind)(payload)  # type: ignore[arg-type]
        except codec.WireError:
            return True
        return False


# ------------------------------------------------------------------------------------------ the trees


def load(kind: str, payload: bytes) -> Any:
    if kind in BINARY:
        return msgpack.unpackb(payload, raw=False)
    return json.loads(payload)


def dump(kind: str, obj: Any) -> bytes:
    if kind in BINARY:
        return msgpack.packb(obj, use_bin_type=True)
    return json.dumps(obj, allow_nan=True).encode()


def is_array(obj: object) -> bool:
    return isinstance(obj, dict) and set(obj) == {"dtype", "shape", "data"}


def nodes(obj: Any, path: Path = ()) -> list[tuple[Path, Any]]:
    """Every value below the top (not v/kind), arrays as one node each (their insides not listed)."""
    out: list[tuple[Path, Any]] = []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else []
    for k, v in items:
        if not path and k in ("v", "kind"):
            continue
        out.append(((*path, k), v))
        if not is_array(v):
            out += nodes(v, (*path, k))
    return out


def get(obj: Any, path: Path) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def put(obj: Any, path: Path, value: Any) -> None:
    get(obj, path[:-1])[path[-1]] = value


def _pick(rng: random.Random, found: list[tuple[Path, Any]]) -> tuple[Path, Any] | None:
    return rng.choice(found) if found else None


def _of(tree: Any, test: Callable[[Any], bool]) -> list[tuple[Path, Any]]:
    return [(p, v) for p, v in nodes(tree) if test(v)]


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# ------------------------------------------------------------------------------------------ mutations

Mutation = Callable[[str, bytes, random.Random, Wire], bytes | None]  # None: does not apply to this kind


def _tree(fn: Callable[[str, Any, random.Random, Wire], bool]) -> Mutation:
    """A mutation of the decoded tree; ``fn`` changes it in place and says whether it applied."""

    def mutation(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes | None:
        tree = load(kind, payload)
        return dump(kind, tree) if fn(kind, tree, rng, w) else None

    return mutation


def random_bytes(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    return rng.randbytes(rng.randrange(0, 300))


def truncated(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    return payload[: rng.randrange(0, len(payload))]


def trailing(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    return payload + rng.choice([b"\x00", b"x", b"{", b"]", b"\xc1", b"\x92\x01\x02"])


def not_utf8_or_not_a_map(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    if kind in BINARY:
        return msgpack.packb(rng.choice([[1, 2], "experience", 7, None, b"\x00"]), use_bin_type=True)
    return rng.choice(
        [b"\xff\xfe{}", b"[1, 2]", b'"summary"', b"null", payload.replace(b"{", b"\xc3\x28{", 1)]
    )


def wrong_version(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    tree = load(kind, payload)
    choices = [0, 2, -1, 2**40, "1", 1.5, None, True, [1]]
    if rng.random() < 0.2:
        del tree["v"]
    else:
        tree["v"] = rng.choice(choices)
    return dump(kind, tree)


def wrong_kind(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    tree = load(kind, payload)
    if rng.random() < 0.2:
        del tree["kind"]
    else:
        tree["kind"] = rng.choice([k for k in [*KINDS, "Experience", "", 1, None] if k != kind])
    return dump(kind, tree)


# Top-level fields a message may leave out (added within its schema version: an older sender's message
# decodes with their defaults), by kind; every other field is required.
OPTIONAL_FIELDS: dict[str, frozenset[str]] = {
    **{cls.kind: cls.added for cls in schema.JSON_MESSAGES},
    **{message.kind: message.added for message in schema.BINARY_MESSAGES},
}


def required_paths(kind: str, tree: Any) -> list[tuple[Any, ...]]:
    """The paths of every value in a map that the message may not leave out."""
    optional = OPTIONAL_FIELDS.get(kind, frozenset())
    return [
        p
        for p, _ in nodes(tree)
        if isinstance(get(tree, p[:-1]), dict) and not (len(p) == 1 and p[0] in optional)
    ]


def _missing(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    if kind == "summary":
        return False
    found = _pick(rng, [(p, None) for p in required_paths(kind, tree)])
    if found is None:
        return False
    del get(tree, found[0][:-1])[found[0][-1]]
    return True


def _wrong_type(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    if kind == "summary":
        return False
    found = _pick(rng, nodes(tree))
    if found is None:
        return False
    path, old = found
    if isinstance(old, dict) and not is_array(old):  # a map field (stats.reject_reasons): a map is its type
        put(tree, path, rng.choice([[1], "x", 1.5]))
    else:
        put(tree, path, rng.choice([{"x": [1]}, {"dtype": "uint8"}, {}]))
    return True


def _non_finite(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    value = rng.choice([math.nan, math.inf, -math.inf])
    found = _pick(rng, _of(tree, lambda v: isinstance(v, float)))
    if found is None:
        if kind != "summary":
            return False
        found = _pick(rng, nodes(tree))
        assert found is not None
    put(tree, found[0], value)
    return True


def _bad_int(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    if kind == "summary":
        return False
    found = _pick(rng, _of(tree, _is_int))
    if found is None:
        return False
    put(tree, found[0], rng.choice([-1, -(2**40), 2**63, True, False, 1.5, "3", None]))
    return True


def _bool_as_int(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    found = _pick(rng, _of(tree, lambda v: isinstance(v, bool)))
    if found is None or kind == "summary":
        return False
    put(tree, found[0], rng.choice([0, 1, 2, "true", None]))
    return True


def _long_string(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    found = _pick(rng, _of(tree, lambda v: isinstance(v, str)))
    if found is None or kind == "summary":
        return False
    put(tree, found[0], "x" * rng.choice([4097, 5000, 60_000]))
    return True


def _long_list(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    """More sequences, Q-values or tensors than any receiver takes (msgpack caps lists at 256, maps 4096)."""
    if kind == "experience":
        tree["sequences"] = tree["sequences"][:1] * rng.choice([257, 300])
    elif kind == "preview":
        tree["q"] = [0.0] * rng.choice([17, 100, 257])
    elif kind == "weights":
        tree["tensors"] = {f"t{i}": {"dtype": "uint8", "shape": [0], "data": b""} for i in range(4097)}
    else:
        return False
    return True


def oversized(kind: str, payload: bytes, rng: random.Random, w: Wire) -> bytes:
    """A valid message padded past its kind's size limit with an extra (otherwise ignored) field."""
    g = w.geom
    limit = LIMITS.get(kind) or codec.experience_limit(g.seq_len, g.frame_size, g.state_size)
    tree = load(kind, payload)
    pad = limit - len(payload) + rng.randrange(1, 64)
    tree["pad"] = b"\x00" * pad if kind in BINARY else "x" * pad
    return dump(kind, tree)


def _ext(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    """A msgpack extension type anywhere (e.g. a pickle smuggled in one): never decoded, refused."""
    if kind not in BINARY:
        return False
    found = _pick(rng, nodes(tree))
    assert found is not None
    put(tree, found[0], msgpack.ExtType(rng.randrange(0, 128), b"\x80\x04cos\nsystem\n."))
    return True


def _arrays(tree: Any) -> list[tuple[Path, Any]]:
    return _of(tree, is_array)


def _an_array(tree: Any, rng: random.Random) -> Any:
    """One of the tree's arrays (its dict, to mutate in place), drawn with ``rng``; None if it has none."""
    found = _pick(rng, _arrays(tree))
    return None if found is None else found[1]


def _wrong_dtype(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    arr = _an_array(tree, rng)
    if arr is None:
        return False
    if rng.random() < 0.5:
        arr["dtype"] = rng.choice(JUNK_DTYPES)
    else:  # an allowed dtype of the same item size: the bytes still fit the shape
        size = np.dtype(arr["dtype"]).itemsize
        arr["dtype"] = rng.choice([d for d in SAME_SIZE[size] if d != arr["dtype"]])
        if arr["dtype"] == "bool":
            arr["data"] = bytes(b % 2 for b in arr["data"]) if arr["data"] else arr["data"]
    return True


def _wrong_shape(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    arr = _an_array(tree, rng)
    if arr is None:
        return False
    shape = list(arr["shape"])
    n = math.prod(shape)
    choices = [
        [n] if len(shape) != 1 else [1, n],  # the same bytes, another geometry
        [*shape, 1],
        [d + 1 for d in shape] or [2],
        [2**31] * rng.randrange(1, 9),  # absurd: no allocation may follow from it
        [-1, *shape[1:]],
        [1] * 9,  # too many dimensions
        [*shape[:-1], 2**40] if shape else [2**40],
        [str(d) for d in shape] or ["1"],
        [True, *shape[1:]] if shape else [True, True],
    ]
    new = rng.choice(choices)
    if new == shape:
        new = [*shape, 2]
    arr["shape"] = new
    return True


def _data_size(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    arr = _an_array(tree, rng)
    if arr is None:
        return False
    data = arr["data"]
    arr["data"] = rng.choice(
        [data[:-1] if data else b"\x00", data + b"\x00", b"", data * 2 or b"\x00", "text"]
    )
    if arr["data"] == data:
        arr["data"] = data + b"\x00"
    return True


def _non_finite_array(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    """NaN or infinity inside a float array (rewards, state; weights with the digest made to fit)."""
    found = _pick(rng, [(p, a) for p, a in _arrays(tree) if a["dtype"] in ("float16", "float32", "float64")])
    if found is None:
        return False
    arr = found[1]
    values = np.frombuffer(arr["data"], np.dtype(arr["dtype"]).newbyteorder("<")).copy()
    if not values.size:
        return False
    values[rng.randrange(values.size)] = rng.choice([np.nan, np.inf, -np.inf])
    arr["data"] = values.tobytes()
    if kind == "weights":
        _redigest(tree)
    return True


def _redigest(tree: Any) -> None:
    tensors = {
        k: np.frombuffer(a["data"], a["dtype"]).reshape(a["shape"]) for k, a in tree["tensors"].items()
    }
    tree["digest"] = codec.weights_digest(tensors)


def _bad_name(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    names = [k for k in ("actor", "role", "id") if isinstance(tree.get(k), str)]
    if not names or kind == "summary":
        return False
    tree[rng.choice(names)] = rng.choice(["a/b", "*", "**", "", "a b", "x?y", "$z", "#", "a" * 129, "ü"])
    return True


def _semantics(kind: str, tree: Any, rng: random.Random, w: Wire) -> bool:
    """Well-formed fields that break a rule of the kind: wrong digest, foreign model, actions out of range,
    a bool array holding 2, real steps that are not a prefix, a tensor the local model does not have..."""
    g = w.geom
    if kind == "weights":
        choice = rng.randrange(5)
        if choice == 0:
            tree["digest"] = f"{rng.getrandbits(256):064x}"
        elif choice == 1:
            tree["model"] = rng.choice(["lstm", "gru", "NCP", ""])
        elif choice == 2:  # a flipped bit in a tensor: the digest no longer fits
            arr = rng.choice(list(tree["tensors"].values()))
            data = bytearray(arr["data"])
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            arr["data"] = bytes(data)
        elif choice == 3:  # an extra tensor, with a digest that fits: the local model has no such tensor
            tree["tensors"]["evil"] = {"dtype": "float32", "shape": [1], "data": b"\x00\x00\x80\x3f"}
            _redigest(tree)
        else:  # a missing tensor, digest fitted
            del tree["tensors"][rng.choice(list(tree["tensors"]))]
            if not tree["tensors"]:
                tree["tensors"] = {"evil": {"dtype": "float32", "shape": [1], "data": b"\x00\x00\x80\x3f"}}
            _redigest(tree)
        return True
    if kind == "experience":
        seq = rng.choice(tree["sequences"])
        choice = rng.randrange(4)
        if choice == 0:
            seq["actions"]["data"] = bytes([g.num_actions + rng.randrange(0, 200)]) * g.seq_len
        elif choice == 1:
            seq[rng.choice(["terminated", "truncated", "mask"])]["data"] = b"\x02" * g.seq_len
        elif choice == 2:
            seq["mask"]["data"] = b"\x00" + b"\x01" * (g.seq_len - 1)  # padding before real steps
        else:
            seq["mask"]["data"] = b"\x00" * g.seq_len  # no real step at all
        return True
    if kind == "preview":
        tree["action"] = len(tree["q"]) + rng.randrange(0, 5)
        return True
    if kind == "obs":
        tree["index"] = tree["num_actors"] + rng.randrange(0, 5)
        return True
    if kind == "action":
        tree["action"] = g.num_actions + rng.randrange(0, 5)
        return True
    if kind == "episode":
        tree["mode"] = rng.choice(["greedy", "TRAIN", ""])
        return True
    return False


MUTATIONS: dict[str, Mutation] = {
    "random-bytes": random_bytes,
    "truncated": truncated,
    "trailing-junk": trailing,
    "not-a-map": not_utf8_or_not_a_map,
    "schema-version": wrong_version,
    "kind": wrong_kind,
    "missing-field": _tree(_missing),
    "wrong-type": _tree(_wrong_type),
    "nan-inf": _tree(_non_finite),
    "bad-int": _tree(_bad_int),
    "bool-as-int": _tree(_bool_as_int),
    "long-string": _tree(_long_string),
    "long-list": _tree(_long_list),
    "oversized": oversized,
    "ext-type": _tree(_ext),
    "dtype": _tree(_wrong_dtype),
    "shape": _tree(_wrong_shape),
    "data-size": _tree(_data_size),
    "nan-in-array": _tree(_non_finite_array),
    "bad-name": _tree(_bad_name),
    "semantics": _tree(_semantics),
}
CHEAP = [m for m in MUTATIONS if m != "oversized"]  # oversized experience payloads are megabytes each


def applies(mutation: str, kind: str, w: Wire) -> bool:
    """Whether ``mutation`` can change a ``kind`` message at all (e.g. JSON has no arrays)."""
    payload = w.valid(kind, np.random.default_rng(0))
    return any(MUTATIONS[mutation](kind, payload, random.Random(i), w) is not None for i in range(20))


def mutate(mutation: str, kind: str, w: Wire, rng: random.Random) -> bytes | None:
    """A ``kind`` message malformed by ``mutation`` (None where it does not apply to this kind)."""
    payload = w.valid(kind, np.random.default_rng(rng.getrandbits(32)))
    return MUTATIONS[mutation](kind, copy.copy(payload), rng, w)


def corpus(
    kind: str, w: Wire, n: int, rng: random.Random, mutations: list[str] | None = None
) -> list[tuple[str, bytes]]:
    """``n`` malformed ``kind`` messages, round-robin over the mutations that apply, each checked refused
    by the decoder the receiving service uses (a random draw that happens to decode is drawn again)."""
    names = [m for m in (mutations or CHEAP) if applies(m, kind, w)]
    out: list[tuple[str, bytes]] = []
    i = 0
    while len(out) < n:
        name = names[i % len(names)]
        i += 1
        payload = mutate(name, kind, w, rng)
        if payload is not None and w.refused(kind, payload):
            out.append((name, payload))
    return out
