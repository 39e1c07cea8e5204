"""The wire format: every message that crosses a process boundary, its codec and its checks.

Binary messages (experience, weights, dashboard previews) are msgpack maps; JSON messages (episodes,
learner stats, pace, heartbeats, the summary) are UTF-8 JSON objects so that any HTTP client of the Zenoh
REST plugin can read them. Every message carries ``"v": SCHEMA_VERSION`` and a ``"kind"``. Numpy
arrays travel as ``{"dtype": name, "shape": [...], "data": raw little-endian bytes}``; nothing is
ever pickled.

Decoding trusts nothing: every ``decode_*`` raises :class:`WireError` (and nothing else) on any
malformed input - wrong types, wrong schema version or kind, missing fields, dtypes outside
:data:`DTYPES`, shapes that do not match the bytes, NaN or infinity, oversized payloads. Sizes are
bounded before anything is allocated: a payload over its kind's limit is refused unread, msgpack
containers and strings are capped, and an array is only built once its declared shape matches the
bytes actually received, so a hostile payload costs at most a few times its own size in memory.
docs/keys.md documents each schema.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import msgpack
import numpy as np

from common.keys import check_name

if TYPE_CHECKING:  # common.types imports torch; the monitor and the router never need it
    from common.types import Sequence

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1

DTYPES: frozenset[str] = frozenset(
    {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16", "float32", "float64"}
)
MAX_NDIM = 8
MAX_SEQUENCES_PER_MESSAGE = 256
MAX_TENSORS = 4096
MAX_WEIGHTS_BYTES = 64 * 1024 * 1024
MAX_JSON_BYTES = 1024 * 1024
_MAX_STR = 4096
_MAX_INT = 2**63 - 1
_EXPERIENCE_OVERHEAD = 64 * 1024


class WireError(ValueError):
    """A message from the network is malformed; it must be counted and dropped, never used."""


# --------------------------------------------------------------------------------------------- arrays


def _pack_array(name: str, value: np.ndarray) -> dict[str, Any]:
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, got {type(value).__name__}")
    dtype = value.dtype.name
    if dtype not in DTYPES:
        raise ValueError(f"{name}: dtype {dtype} cannot travel (allowed: {', '.join(sorted(DTYPES))})")
    if value.dtype.byteorder == ">":
        value = value.astype(value.dtype.newbyteorder("<"))
    flat = np.ascontiguousarray(value).reshape(-1).view(np.uint8)
    return {"dtype": dtype, "shape": list(value.shape), "data": flat.data}


def _unpack_array(name: str, obj: object) -> np.ndarray:
    """Rebuild an array, checking the declaration against the bytes before allocating anything."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise WireError(f"{name}: expected an array map with dtype, shape and data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise WireError(f"{name}: dtype {dtype!r} is not one of {', '.join(sorted(DTYPES))}")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError(f"{name}: shape must be a list of at most {MAX_NDIM} dimensions, got {shape!r:.80}")
    for d in shape:
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 2**31:
            raise WireError(f"{name}: bad dimension {d!r} in shape {shape!r:.80}")
    if not isinstance(data, bytes):
        raise WireError(f"{name}: data must be bytes, got {type(data).__name__}")
    dt = np.dtype(dtype).newbyteorder("<")
    expected = math.prod(shape) * dt.itemsize
    if len(data) != expected:
        raise WireError(f"{name}: shape {tuple(shape)} of {dtype} needs {expected} bytes, got {len(data)}")
    if dtype == "bool" and data and int(np.frombuffer(data, np.uint8).max()) > 1:
        raise WireError(f"{name}: bool array holds bytes other than 0 and 1")
    return np.frombuffer(data, dtype=dt).astype(dt.newbyteorder("="), copy=True).reshape(shape)


# --------------------------------------------------------------------------------------------- helpers


def _refuse_ext(code: int, data: bytes) -> object:
    raise WireError(f"msgpack extension type {code} is not allowed")


def _unpack(payload: object, kind: str, max_bytes: int) -> dict[str, Any]:
    """Decode a msgpack message of ``kind`` with every container bounded; check v and kind."""
    data = _as_bytes(payload, kind, max_bytes)
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=_MAX_STR,
            max_bin_len=max_bytes,
            max_array_len=MAX_SEQUENCES_PER_MESSAGE,
            max_map_len=MAX_TENSORS,
            max_ext_len=0,
            ext_hook=_refuse_ext,
        )
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"{kind}: not a valid msgpack message ({type(exc).__name__}: {exc})") from None
    return _check_header(obj, kind)


def _as_bytes(payload: object, kind: str, max_bytes: int) -> bytes:
    if isinstance(payload, bytearray | memoryview):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        raise WireError(f"{kind}: payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise WireError(f"{kind}: payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    return payload


def _check_header(obj: object, kind: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise WireError(f"{kind}: expected a map at the top level, got {type(obj).__name__}")
    v = obj.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"{kind}: missing or non-integer schema version 'v' ({v!r:.40})")
    if v != SCHEMA_VERSION:
        raise WireError(f"{kind}: schema version {v}, this build speaks {SCHEMA_VERSION}")
    if obj.get("kind") != kind:
        raise WireError(f"expected a {kind!r} message, got kind {obj.get('kind')!r:.40}")
    return obj


def _need(obj: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in obj:
        raise WireError(f"{what}: missing field {key!r}")
    return obj[key]


def _int(value: object, what: str, lo: int = 0, hi: int = _MAX_INT) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"{what}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError(f"{what}: {value} is outside [{lo}, {hi}]")
    return value


def _float(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise WireError(f"{what}: expected a number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise WireError(f"{what}: {value} is not finite")
    return out


def _str(value: object, what: str, max_len: int = _MAX_STR) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        raise WireError(f"{what}: expected a string of at most {max_len} characters, got {value!r:.60}")
    return value


def _name(value: object, what: str) -> str:
    try:
        return check_name(what, value)  # type: ignore[arg-type]
    except ValueError as exc:
        raise WireError(str(exc)) from None


def _bool(value: object, what: str) -> bool:
    if not isinstance(value, bool):
        raise WireError(f"{what}: expected a boolean, got {type(value).__name__}")
    return value


# --------------------------------------------------------------------------------------------- experience


class ExperienceMsg(NamedTuple):
    actor_id: str
    sequences: list[Sequence]
    sent_time: float


_SEQ_ARRAYS = ("obs", "actions", "rewards", "terminated", "truncated", "mask", "state")


def encode_experience(actor_id: str, seqs: list[Sequence]) -> bytes:
    """One actor's batch of sequences (at most MAX_SEQUENCES_PER_MESSAGE) as one msgpack message."""
    check_name("actor", actor_id)
    if not 1 <= len(seqs) <= MAX_SEQUENCES_PER_MESSAGE:
        raise ValueError(f"experience: {len(seqs)} sequences, expected 1 to {MAX_SEQUENCES_PER_MESSAGE}")
    packed = []
    for i, s in enumerate(seqs):
        item: dict[str, Any] = {a: _pack_array(f"sequences[{i}].{a}", getattr(s, a)) for a in _SEQ_ARRAYS}
        item["first"] = bool(s.first)
        item["policy_version"] = int(s.policy_version)
        packed.append(item)
    msg = {
        "v": SCHEMA_VERSION,
        "kind": "experience",
        "actor": actor_id,
        "time": time.time(),
        "sequences": packed,
    }
    return msgpack.packb(msg, use_bin_type=True)


def experience_limit(seq_len: int, frame_size: int, state_size: int) -> int:
    """The largest experience payload accepted for this geometry (MAX_SEQUENCES_PER_MESSAGE sequences)."""
    per_seq = (seq_len + 1) * frame_size * frame_size + seq_len * 8 + state_size * 4 + 1024
    return MAX_SEQUENCES_PER_MESSAGE * per_seq + _EXPERIENCE_OVERHEAD


def decode_experience(
    payload: bytes, *, seq_len: int, frame_size: int, state_size: int, num_actions: int | None = None
) -> ExperienceMsg:
    """Rebuild and validate every sequence (:meth:`Sequence.validate`); WireError on anything wrong."""
    from common.types import NUM_ACTIONS, Sequence

    try:
        obj = _unpack(payload, "experience", experience_limit(seq_len, frame_size, state_size))
        actor = _name(_need(obj, "actor", "experience"), "actor")
        sent = _float(_need(obj, "time", "experience"), "experience.time")
        raw = _need(obj, "sequences", "experience")
        if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_SEQUENCES_PER_MESSAGE:
            raise WireError(f"experience.sequences: expected a list of 1 to {MAX_SEQUENCES_PER_MESSAGE}")
        seqs = []
        for i, item in enumerate(raw):
            what = f"experience.sequences[{i}]"
            if not isinstance(item, dict):
                raise WireError(f"{what}: expected a map, got {type(item).__name__}")
            arrays = {a: _unpack_array(f"{what}.{a}", _need(item, a, what)) for a in _SEQ_ARRAYS}
            seq = Sequence(
                **arrays,
                first=_bool(_need(item, "first", what), f"{what}.first"),
                policy_version=_int(_need(item, "policy_version", what), f"{what}.policy_version"),
            )
            try:
                seq.validate(
                    seq_len, frame_size, state_size, NUM_ACTIONS if num_actions is None else num_actions
                )
            except ValueError as exc:
                raise WireError(f"{what}: {exc}") from None
            seqs.append(seq)
        return ExperienceMsg(actor, seqs, sent)
    except WireError:
        raise
    except Exception as exc:  # a check above missed a case: still never let it out as anything else
        raise WireError(f"experience: malformed ({type(exc).__name__}: {exc})") from None


# --------------------------------------------------------------------------------------------- weights


class WeightsMsg(NamedTuple):
    version: int
    model_name: str
    digest: str
    tensors: dict[str, np.ndarray]
    sent_time: float = 0.0


TensorSpec = dict[str, tuple[tuple[int, ...], str]]


def tensor_spec(tensors: Mapping[str, np.ndarray]) -> TensorSpec:
    """name -> (shape, dtype name): the ``expected`` argument of :func:`decode_weights` for a local model."""
    return {k: (tuple(int(d) for d in v.shape), v.dtype.name) for k, v in tensors.items()}


def weights_digest(tensors: Mapping[str, np.ndarray]) -> str:
    """sha256 over name, dtype, shape and little-endian bytes of every tensor, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = tensors[name]
        a = a.astype(a.dtype.newbyteorder("<")) if a.dtype.byteorder == ">" else a
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        header = f"{name}\0{a.dtype.name}\0{','.join(str(d) for d in a.shape)}\0{flat.size}\0"
        h.update(header.encode())
        h.update(flat.data)
    return h.hexdigest()


def encode_weights(version: int, model_name: str, tensors: dict[str, np.ndarray]) -> bytes:
    """Versioned weights with their digest (tensors: e.g. a state_dict moved to numpy)."""
    if isinstance(version, bool) or not isinstance(version, int | np.integer) or version < 0:
        raise ValueError(f"weights: version must be an int >= 0, got {version!r}")
    if not tensors or len(tensors) > MAX_TENSORS:
        raise ValueError(f"weights: expected 1 to {MAX_TENSORS} tensors, got {len(tensors)}")
    msg = {
        "v": SCHEMA_VERSION,
        "kind": "weights",
        "version": int(version),
        "model": str(model_name),
        "digest": weights_digest(tensors),
        "time": time.time(),
        "tensors": {str(k): _pack_array(f"tensors[{k}]", v) for k, v in tensors.items()},
    }
    return msgpack.packb(msg, use_bin_type=True)


def decode_weights(
    payload: bytes,
    *,
    model_name: str,
    expected: Mapping[str, tuple[tuple[int, ...], str]] | None = None,
    max_bytes: int = MAX_WEIGHTS_BYTES,
) -> WeightsMsg:
    """Check model, digest, names, shapes, dtypes and finiteness; WireError on anything wrong."""
    try:
        obj = _unpack(payload, "weights", max_bytes)
        version = _int(_need(obj, "version", "weights"), "weights.version")
        model = _str(_need(obj, "model", "weights"), "weights.model", 64)
        if model != model_name:
            raise WireError(f"weights: for model {model!r}, this process runs {model_name!r}")
        digest = _str(_need(obj, "digest", "weights"), "weights.digest", 64)
        sent = _float(_need(obj, "time", "weights"), "weights.time")
        raw = _need(obj, "tensors", "weights")
        if not isinstance(raw, dict) or not raw:
            raise WireError("weights.tensors: expected a non-empty map")
        tensors = {}
        for name, value in raw.items():
            _str(name, "weights tensor name", 256)
            tensors[name] = _unpack_array(f"weights.tensors[{name}]", value)
        if weights_digest(tensors) != digest:
            raise WireError(f"weights v{version}: digest mismatch (corrupted or tampered)")
        if expected is not None:
            missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
            if missing or extra:
                raise WireError(f"weights v{version}: missing tensors {missing[:5]}, unexpected {extra[:5]}")
            for name, (shape, dtype) in expected.items():
                got = tensors[name]
                if got.shape != tuple(shape) or got.dtype.name != dtype:
                    raise WireError(
                        f"weights v{version}: {name} is {got.dtype.name}{list(got.shape)}, "
                        f"expected {dtype}{list(shape)}"
                    )
        for name, t in tensors.items():
            if t.dtype.kind == "f" and not np.isfinite(t).all():
                raise WireError(f"weights v{version}: {name} contains NaN or infinity")
        return WeightsMsg(version, model, digest, tensors, sent)
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"weights: malformed ({type(exc).__name__}: {exc})") from None


class VersionGate:
    """Accepts a weights version only if it is newer than the last one accepted (thread-safe)."""

    def __init__(self, last: int = -1) -> None:
        self._last = last
        self._lock = threading.Lock()

    @property
    def last(self) -> int:
        return self._last

    def accept(self, version: int) -> bool:
        with self._lock:
            if version <= self._last:
                return False
            self._last = version
            return True


# --------------------------------------------------------------------------------------------- preview

MAX_PREVIEW_BYTES = 256 * 1024
MAX_PREVIEW_SIDE = 512
MAX_PREVIEW_ACTIONS = 16


def _preview_frame_ok(frame: np.ndarray) -> bool:
    sides_ok = all(1 <= d <= MAX_PREVIEW_SIDE for d in frame.shape)
    return frame.dtype == np.uint8 and frame.ndim == 2 and sides_ok


@dataclass(frozen=True, slots=True)
class Preview:
    """One frame an actor's environment saw, the action taken on it and the Q-values it was chosen from."""

    actor: str
    frame: np.ndarray  # uint8 [H, W]: the preprocessed frame (85x85 by default), what the network saw
    action: int  # the action taken on this frame
    q: tuple[float | None, ...]  # Q-value of every action (None where not finite)
    mode: Mode  # "train" (exploring) or "eval" (greedy)
    env: int = 0  # which of the actor's environments
    policy_version: int = 0
    time: float = field(default_factory=time.time)


def encode_preview(p: Preview) -> bytes:
    """A preview as msgpack (the frame as a raw uint8 array map); ValueError on a producer's bug."""
    check_name("actor", p.actor)
    frame = np.asarray(p.frame)
    if not _preview_frame_ok(frame):
        raise ValueError(f"preview: frame must be uint8 [H, W], got {frame.dtype}{list(frame.shape)}")
    q = [None if v is None or not math.isfinite(float(v)) else float(v) for v in p.q]
    if not 1 <= len(q) <= MAX_PREVIEW_ACTIONS or not 0 <= int(p.action) < len(q):
        raise ValueError(f"preview: action {p.action} with {len(q)} Q-values")
    if p.mode not in ("train", "eval"):
        raise ValueError(f"preview: mode must be 'train' or 'eval', got {p.mode!r}")
    msg = {
        "v": SCHEMA_VERSION,
        "kind": "preview",
        "actor": p.actor,
        "env": int(p.env),
        "mode": p.mode,
        "action": int(p.action),
        "q": q,
        "policy_version": int(p.policy_version),
        "time": float(p.time),
        "frame": _pack_array("preview.frame", frame),
    }
    return msgpack.packb(msg, use_bin_type=True)


def decode_preview(payload: bytes, *, frame_size: int | None = None) -> Preview:
    """Check every field (frame uint8 [H, W], [frame_size]^2 if given; action < len(q)); WireError if bad."""
    try:
        obj = _unpack(payload, "preview", MAX_PREVIEW_BYTES)
        frame = _unpack_array("preview.frame", _need(obj, "frame", "preview"))
        got = f"{frame.dtype.name}{list(frame.shape)}"
        if not _preview_frame_ok(frame):
            raise WireError(f"preview.frame: expected uint8 [H, W] (sides <= {MAX_PREVIEW_SIDE}), got {got}")
        if frame_size is not None and frame.shape != (frame_size, frame_size):
            raise WireError(f"preview.frame: {got}, this run's frames are {frame_size}x{frame_size}")
        raw_q = _need(obj, "q", "preview")
        if not isinstance(raw_q, list) or not 1 <= len(raw_q) <= MAX_PREVIEW_ACTIONS:
            raise WireError(f"preview.q: expected a list of 1 to {MAX_PREVIEW_ACTIONS} numbers")
        q = tuple(_opt_float(v, f"preview.q[{i}]") for i, v in enumerate(raw_q))
        return Preview(
            actor=_name(_need(obj, "actor", "preview"), "actor"),
            frame=frame,
            action=_int(_need(obj, "action", "preview"), "preview.action", 0, len(q) - 1),
            q=q,
            mode=_mode(_need(obj, "mode", "preview"), "preview.mode"),
            env=_int(_need(obj, "env", "preview"), "preview.env", 0, 1024),
            policy_version=_int(_need(obj, "policy_version", "preview"), "preview.policy_version"),
            time=_float(_need(obj, "time", "preview"), "preview.time"),
        )
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"preview: malformed ({type(exc).__name__}: {exc})") from None


# --------------------------------------------------------------------------------------------- JSON


Mode = Literal["train", "eval"]


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """One finished episode, as an actor reports it (one row of episodes.csv)."""

    actor: str
    episode: int  # the actor's own episode counter
    success: bool  # the monster was killed before the time limit
    steps: int  # agent steps (actions)
    tics: int  # game tics
    score: float  # the game's own score (basic: +101 for the kill, -1 per tic, -5 per shot)
    policy_version: int  # weights version that played it (the oldest, if it changed mid-episode)
    mode: Mode  # "train" (exploring) or "eval" (greedy)
    noise_sigma: float = 0.0  # pixel noise std applied to the frames
    aborted: bool = False  # cut short (engine crash, shutdown): neither success nor failure
    temperature: float = 0.0  # Boltzmann temperature used (0 for greedy evaluation)
    time: float = field(default_factory=time.time)  # unix seconds at the episode end


@dataclass(frozen=True, slots=True)
class LearnerStats:
    """The learner's figures, published about once a second."""

    updates: int = 0  # gradient updates since the run started
    updates_per_s: float = 0.0
    samples_per_s: float = 0.0  # sequence-steps trained per second
    env_steps: int = 0  # environment steps received
    loss: float | None = None  # mean loss over the last period (None before the first update)
    mean_q: float | None = None
    replay_size: int = 0  # sequences in replay
    policy_version: int = 0  # the latest published weights version
    policy_lag: float | None = None  # mean of (learner version - sequence policy_version), recent sequences
    rejected_messages: int = 0  # malformed messages refused
    dropped_messages: int = 0  # good messages dropped because the ingest queue was full
    time: float = field(default_factory=time.time)
    device: str = "cpu"  # where the learner trains, e.g. "cpu (1 threads)" or "cuda:0 (NVIDIA H100)"
    stale_sequences: int = 0  # sequences refused for a policy lag above learn.max_policy_lag
    # The replay-ratio limiter (common/pacing.py); optional on the wire (an older learner omits them).
    replay_ratio: float | None = None  # achieved: sequence-steps trained per env step, last 30 s
    replay_ratio_target: float | None = None  # learn.replay_ratio
    actors_held: bool = False  # the learner tells the actors to hold now
    held_share: float = 0.0  # share of the last stats period it told them to hold
    holds: int = 0  # holds begun since this learner started


@dataclass(frozen=True, slots=True)
class Pace:
    """The learner's word to the actors (``ai/pace``, about 10 Hz and at once on a change): hold or run.

    ``hold`` is all an actor acts on; the rest is for people and the monitor."""

    hold: bool
    learning: bool = False  # replay holds replay.min_size sequences: the limiter is active
    excess_steps: float = 0.0  # env steps received beyond what was trained at the target (<0: ahead)
    replay_ratio: float | None = None  # achieved over the last 30 s
    target: float = 1.0  # learn.replay_ratio
    time: float = field(default_factory=time.time)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """An application heartbeat: a hung process keeps its liveliness token but stops sending these."""

    role: str
    id: str
    time: float = field(default_factory=time.time)
    env_steps: int = 0  # environment steps since the process started (actors)
    steps_per_s: float = 0.0
    episodes: int = 0
    policy_version: int = 0
    buffered: int = 0  # actors: experience sequences held back (no learner alive)
    dropped: int = 0  # actors: sequences dropped from that buffer since the process started
    rejected_messages: int = 0  # malformed messages this process refused (weights, actions, observations)
    held: bool = False  # actors: told to hold by the learner's replay-ratio limiter (ai/pace) right now


def _opt_float(value: object, what: str) -> float | None:
    return None if value is None else _float(value, what)


def _mode(value: object, what: str) -> str:
    if value not in ("train", "eval"):
        raise WireError(f"{what}: expected 'train' or 'eval', got {value!r:.40}")
    return value  # type: ignore[return-value]


def _share(value: object, what: str) -> float:
    out = _float(value, what)
    if not 0.0 <= out <= 1.0:
        raise WireError(f"{what}: {out} is not a share in [0, 1]")
    return out


def _positive(value: object, what: str) -> float:
    out = _float(value, what)
    if not out > 0:
        raise WireError(f"{what}: {out} is not positive")
    return out


_Check = Callable[[object, str], Any]
_SPECS: dict[type, dict[str, _Check]] = {
    EpisodeRecord: {
        "actor": _name,
        "episode": _int,
        "success": _bool,
        "steps": _int,
        "tics": _int,
        "score": _float,
        "policy_version": _int,
        "mode": _mode,
        "noise_sigma": _float,
        "aborted": _bool,
        "temperature": _float,
        "time": _float,
    },
    LearnerStats: {
        "updates": _int,
        "updates_per_s": _float,
        "samples_per_s": _float,
        "env_steps": _int,
        "loss": _opt_float,
        "mean_q": _opt_float,
        "replay_size": _int,
        "policy_version": _int,
        "policy_lag": _opt_float,
        "rejected_messages": _int,
        "dropped_messages": _int,
        "time": _float,
        "device": lambda v, what: _str(v, what, 128),
        "stale_sequences": _int,
        "replay_ratio": _opt_float,
        "replay_ratio_target": _opt_float,
        "actors_held": _bool,
        "held_share": _share,
        "holds": _int,
    },
    Pace: {
        "hold": _bool,
        "learning": _bool,
        "excess_steps": _float,
        "replay_ratio": _opt_float,
        "target": _positive,
        "time": _float,
    },
    Heartbeat: {
        "role": _name,
        "id": _name,
        "time": _float,
        "env_steps": _int,
        "steps_per_s": _float,
        "episodes": _int,
        "policy_version": _int,
        "buffered": _int,
        "dropped": _int,
        "rejected_messages": _int,
        "held": _bool,
    },
}
_KINDS: dict[type, str] = {
    EpisodeRecord: "episode",
    LearnerStats: "stats",
    Heartbeat: "heartbeat",
    Pace: "pace",
}
# Fields added within schema version 1: a message without them (an older sender) gets the default.
_ADDED: dict[type, frozenset[str]] = {
    LearnerStats: frozenset({"replay_ratio", "replay_ratio_target", "actors_held", "held_share", "holds"}),
    Heartbeat: frozenset({"held"}),
}


def _reject_constant(name: str) -> float:
    raise WireError(f"JSON constant {name} is not allowed")


def _json_obj(payload: object, kind: str) -> dict[str, Any]:
    data = _as_bytes(payload, kind, MAX_JSON_BYTES)
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"{kind}: not UTF-8 JSON ({type(exc).__name__}: {exc})") from None
    return _check_header(obj, kind)


def _finite_or_none(value: Any) -> Any:
    """NaN/inf -> None throughout a JSON tree (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, np.generic):
        return _finite_or_none(value.item())
    return value


def _encode_record(record: Any) -> bytes:
    cls = type(record)
    body = _finite_or_none(asdict(record))
    for name, check in _SPECS[cls].items():  # the producer's bug fails loudly at the producer
        try:
            body[name] = check(body[name], f"{_KINDS[cls]}.{name}")
        except WireError as exc:
            raise ValueError(str(exc)) from None
    out = {"v": SCHEMA_VERSION, "kind": _KINDS[cls], **body}
    return json.dumps(out, allow_nan=False, separators=(",", ":")).encode()


def _record_from(obj: Mapping[str, Any], cls: type) -> Any:
    kind = _KINDS[cls]
    added = _ADDED.get(cls, frozenset())
    values = {
        f.name: _SPECS[cls][f.name](_need(obj, f.name, kind), f"{kind}.{f.name}")
        for f in fields(cls)
        if f.name in obj or f.name not in added
    }
    return cls(**values)  # unknown extra fields are ignored (additions within a schema version)


def _decode_record(payload: object, cls: type) -> Any:
    kind = _KINDS[cls]
    try:
        return _record_from(_json_obj(payload, kind), cls)
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"{kind}: malformed ({type(exc).__name__}: {exc})") from None


def episode_from_dict(obj: Mapping[str, Any]) -> EpisodeRecord:
    """An EpisodeRecord from already-typed values (a parsed CSV row), with the decoder's checks."""
    try:
        return _record_from(obj, EpisodeRecord)
    except WireError:
        raise
    except Exception as exc:
        raise WireError(f"episode: malformed ({type(exc).__name__}: {exc})") from None


def encode_episode(record: EpisodeRecord) -> bytes:
    return _encode_record(record)


def decode_episode(payload: bytes) -> EpisodeRecord:
    return _decode_record(payload, EpisodeRecord)


def encode_stats(stats: LearnerStats) -> bytes:
    """NaN/inf in the optional figures (a diverged loss) travel as null; elsewhere they raise ValueError."""
    return _encode_record(stats)


def decode_stats(payload: bytes) -> LearnerStats:
    return _decode_record(payload, LearnerStats)


def encode_pace(pace: Pace) -> bytes:
    return _encode_record(pace)


def decode_pace(payload: bytes) -> Pace:
    """WireError on anything malformed; an actor then ignores it (counted) and keeps its last word."""
    return _decode_record(payload, Pace)


def encode_heartbeat(beat: Heartbeat) -> bytes:
    return _encode_record(beat)


def decode_heartbeat(payload: bytes) -> Heartbeat:
    return _decode_record(payload, Heartbeat)


def summary_json(summary: Mapping[str, Any], indent: int | None = None) -> str:
    """The summary as JSON text with its header; NaN/inf become null."""
    body = {"v": SCHEMA_VERSION, "kind": "summary", **_finite_or_none(dict(summary))}
    return json.dumps(body, allow_nan=False, indent=indent, separators=None if indent else (",", ":"))


def encode_summary(summary: Mapping[str, Any]) -> bytes:
    return summary_json(summary).encode()


def decode_summary(payload: bytes) -> dict[str, Any]:
    """The summary dict (without ``v`` and ``kind``); its fields are those of metrics.build_summary."""
    obj = _json_obj(payload, "summary")
    return {k: v for k, v in obj.items() if k not in ("v", "kind")}


# --------------------------------------------------------------------------------------------- replays


class ReplayFilter:
    """Remembers the digests of the last ``size`` payloads offered: an exact repeat is a replay.

    Every experience and episode message carries its send time, so two honest messages are never
    byte-equal; a repeat is a duplicate or a replay, and taking it again would inflate the replay
    buffer, the learner's step count or the monitor's figures. Memory is bounded (16-byte digests);
    a repeat older than ``size`` messages passes (for experience, the learner's policy-lag limit then
    bounds what it can do). Thread-safe.
    """

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._seen: dict[bytes, None] = {}  # insertion-ordered: the oldest goes first
        self._lock = threading.Lock()

    def seen(self, payload: bytes | bytearray | memoryview) -> bool:
        """True if ``payload`` was offered before (within the window); else remember it and say False."""
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        with self._lock:
            if digest in self._seen:
                return True
            self._seen[digest] = None
            if len(self._seen) > self._size:
                del self._seen[next(iter(self._seen))]
            return False


# --------------------------------------------------------------------------------------------- rejects


class RejectCounter:
    """Counts refused messages by reason (thread-safe) and logs them, one line per reason per period."""

    def __init__(
        self,
        logger: logging.Logger | None = None,
        log_every_s: float = 10.0,
        what: str = "rejected {} message",
    ) -> None:
        self._log = logger or log
        self._every = log_every_s
        self._what = what
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def reject(self, reason: str, exc: BaseException | str | None = None) -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            self._unlogged[reason] = self._unlogged.get(reason, 0) + 1
            if now - self._last_log.get(reason, -math.inf) < self._every:
                return
            n, self._unlogged[reason] = self._unlogged[reason], 0
            self._last_log[reason] = now
        more = f" ({n} since the last report)" if n > 1 else ""
        self._log.warning("%s%s: %s", self._what.format(reason), more, exc if exc is not None else "")

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)
