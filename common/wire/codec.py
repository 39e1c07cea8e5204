"""The wire format: the framing, size bounds and array checks of every message that crosses a process.

Binary messages (experience, weights, dashboard previews, and remote inference's observations and
actions) are msgpack maps; JSON messages (episodes, learner stats, pace, heartbeats, the summary) are
UTF-8 JSON objects so that any HTTP client of the Zenoh REST plugin can read them. Every message carries
``"v": SCHEMA_VERSION`` and a ``"kind"``. Numpy arrays travel as ``{"dtype": name, "shape": [...],
"data": raw little-endian bytes}``; nothing is ever pickled.

Every message's fields are declared once, in :mod:`common.wire.schema`: the msgpack messages are written
and read field by field from their :class:`~common.wire.schema.Binary` declaration, the JSON ones are
checked by their msgspec Struct; this module frames and bounds them.

Decoding trusts nothing: every ``decode_*`` raises :class:`WireError` (and nothing else) on any
malformed input - wrong types, wrong schema version or kind, missing fields, dtypes outside
:data:`DTYPES`, shapes that do not match the bytes, NaN or infinity, oversized payloads. Sizes are
bounded before anything is allocated: a payload over its kind's limit is refused unread, msgpack
containers and strings are capped, and an array is only built once its declared shape matches the
bytes actually received, so a hostile payload costs at most a few times its own size in memory.
:func:`decoder` is the one wrapper that turns any other exception of a decoder into
:class:`WireError`. Replay defence and reject counting are :mod:`common.wire.admission`'s.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, ParamSpec, TypeVar

import msgpack
import msgspec
import numpy as np

from common.sequences import NUM_ACTIONS, Sequence
from common.wire import schema
from common.wire.keys import check_name
from common.wire.schema import Message, Mode, wire_type

DTYPES: frozenset[str] = frozenset(
    {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16", "float32", "float64"}
)
MAX_NDIM = 8
MAX_TENSORS = 4096
MAX_WEIGHTS_BYTES = 64 * 1024 * 1024
MAX_JSON_BYTES = 1024 * 1024
_MAX_STR = 4096
_MAX_INT = 2**63 - 1
_EXPERIENCE_OVERHEAD = 64 * 1024


class WireError(ValueError):
    """A message from the network is malformed; it must be counted and dropped, never used."""


_P = ParamSpec("_P")
_R = TypeVar("_R")
_M = TypeVar("_M", bound=Message)


def decoder(kind: str, codec: str = "msgpack") -> Callable[[Callable[_P, _R]], Callable[_P, _R]]:
    """Make a decoder raise only :class:`WireError`: whatever else it raises (a check that missed a
    case, the parser's own error) becomes one naming ``kind``. The one such wrapper of every decoder."""

    def wrap(fn: Callable[_P, _R]) -> Callable[_P, _R]:
        @functools.wraps(fn)
        def decode(*args: _P.args, **kwargs: _P.kwargs) -> _R:
            try:
                return fn(*args, **kwargs)
            except WireError:
                raise
            except Exception as exc:
                raise WireError(f"{kind}: malformed {codec} message ({type(exc).__name__}: {exc})") from None

        return decode

    return wrap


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
    obj = msgpack.unpackb(  # its errors: the caller's @decoder makes them WireError
        data,
        raw=False,
        strict_map_key=True,
        use_list=True,
        max_str_len=_MAX_STR,
        max_bin_len=max_bytes,
        max_array_len=schema.MAX_SEQUENCES_PER_MESSAGE,
        max_map_len=MAX_TENSORS,
        max_ext_len=0,
        ext_hook=_refuse_ext,
    )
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
    if v != schema.SCHEMA_VERSION:
        raise WireError(f"{kind}: schema version {v}, this build speaks {schema.SCHEMA_VERSION}")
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


def _opt_float(value: object, what: str) -> float | None:
    return None if value is None else _float(value, what)


def _mode(value: object, what: str) -> Mode:
    if value not in ("train", "eval"):
        raise WireError(f"{what}: expected 'train' or 'eval', got {value!r:.40}")
    return value


# --------------------------------------------------------------------------------------------- fields
# Every msgpack message is written and read field by field from its declaration in common.wire.schema.

_NO_SIZES: Mapping[str, int] = {}


def _packed(message: schema.Binary, values: Mapping[str, Any]) -> bytes:
    """``v``, ``kind``, then ``values`` in the declared order (a field missing or extra: ValueError)."""
    if set(values) != set(message.names):
        raise ValueError(f"{message.kind}: fields {sorted(values)}, declared {sorted(message.names)}")
    head = {"v": schema.SCHEMA_VERSION, "kind": message.kind}
    packed: bytes = msgpack.packb(head | {name: values[name] for name in message.names}, use_bin_type=True)
    return packed


def _read(obj: Mapping[str, Any], f: schema.Scalar, where: str, sizes: Mapping[str, int] = _NO_SIZES) -> Any:
    """The value of the declared field ``f`` of the map ``obj`` (the message or a map in it), checked
    against its type and bounds; a field added within the schema version may be missing (its default)."""
    if f.name not in obj:
        if f.added:
            return f.default
        raise WireError(f"{where}: missing field {f.name!r}")
    value, what = obj[f.name], f"{where}.{f.name}"
    lo = 0 if f.lo is None else schema.dim(f.lo, sizes)
    hi = _MAX_INT if f.hi is None else schema.dim(f.hi, sizes)
    if f.type == "int":
        return _int(value, what, lo, hi)
    if f.type == "float":
        return _float(value, what)
    if f.type == "bool":
        return _bool(value, what)
    if f.type == "name":
        return _name(value, what)
    if f.type == "mode":
        return _mode(value, what)
    if f.type in ("str", "hex"):
        text = _str(value, what, hi)
        if f.type == "hex" and not EPOCH_RE.fullmatch(text):
            raise WireError(f"{what}: {text!r} is not lowercase hex")
        return text
    if f.type == "floats":
        if not isinstance(value, list) or not lo <= len(value) <= hi:
            raise WireError(f"{what}: expected a list of {lo} to {hi} numbers")
        return tuple(_opt_float(v, f"{what}[{i}]") for i, v in enumerate(value))
    if f.type == "sequences":
        if not isinstance(value, list) or not lo <= len(value) <= hi:
            raise WireError(f"{what}: expected a list of {lo} to {hi}")
        return value
    if f.type == "arrays":
        if not isinstance(value, dict) or not lo <= len(value) <= hi:
            raise WireError(f"{what}: expected a map of {lo} to {hi} arrays")
        return {
            _str(k, f"{where} tensor name", 256): _unpack_array(f"{what}[{k}]", v) for k, v in value.items()
        }
    raise AssertionError(f"{what}: no reader for type {f.type!r}")


def _read_all(
    obj: Mapping[str, Any],
    message: schema.Binary,
    where: str,
    sizes: Mapping[str, int] = _NO_SIZES,
    done: Mapping[str, Any] = _NO_SIZES,
) -> dict[str, Any]:
    """Every declared field of ``obj`` but those already ``done``: scalars checked (:func:`_read`), arrays
    rebuilt (dtype and shape checked against the bytes; against the declaration by the caller)."""
    out: dict[str, Any] = dict(done)
    for f in message.fields:
        if f.name in done:
            continue
        if isinstance(f, schema.Array):
            out[f.name] = _unpack_array(f"{where}.{f.name}", _need(obj, f.name, where))
        else:
            out[f.name] = _read(obj, f, where, sizes)
    return out


def _check_frame(what: str, frame: np.ndarray, spec: schema.Array, shape: tuple[int, ...] | None) -> None:
    """A frame of the declared dtype and number of dimensions and, if given, of ``shape``."""
    ok = frame.dtype.name == spec.dtype and frame.ndim == len(spec.shape)
    if not ok or (shape is not None and frame.shape != shape):
        want = list(shape) if shape is not None else list(spec.shape)
        raise WireError(f"{what}: expected {spec.dtype} {want}, got {frame.dtype} {list(frame.shape)}")


# --------------------------------------------------------------------------------------------- experience


class ExperienceMsg(NamedTuple):
    actor_id: str
    sequences: list[Sequence]
    sent_time: float
    scenario: str = "basic"  # the scenario of the games played (a message without one: basic)


# Top-level experience fields added within schema version 1: a message without them is an older sender's.
EXPERIENCE_ADDED: frozenset[str] = schema.EXPERIENCE.added


def encode_experience(actor_id: str, seqs: list[Sequence], scenario: str = "basic") -> bytes:
    """One actor's batch of sequences (at most MAX_SEQUENCES_PER_MESSAGE) as one msgpack message, from
    games of ``scenario``."""
    check_name("actor", actor_id)
    if not 1 <= len(seqs) <= schema.MAX_SEQUENCES_PER_MESSAGE:
        raise ValueError(
            f"experience: {len(seqs)} sequences, expected 1 to {schema.MAX_SEQUENCES_PER_MESSAGE}"
        )
    packed = []
    for i, s in enumerate(seqs):
        scalars = {"first": bool(s.first), "policy_version": int(s.policy_version)}
        packed.append(
            {
                f.name: _pack_array(f"sequences[{i}].{f.name}", getattr(s, f.name))
                if isinstance(f, schema.Array)
                else scalars[f.name]
                for f in schema.SEQUENCE.fields
            }
        )
    values = {"actor": actor_id, "time": time.time(), "scenario": str(scenario), "sequences": packed}
    return _packed(schema.EXPERIENCE, values)


def experience_limit(
    seq_len: int, frame_size: int, state_size: int, sequences: int = schema.MAX_SEQUENCES_PER_MESSAGE
) -> int:
    """The largest experience payload accepted for this geometry: ``sequences`` sequences (by default
    MAX_SEQUENCES_PER_MESSAGE, the decoder's limit), each its declared arrays plus 1 KiB of framing."""
    sizes = {"T": seq_len, "H": frame_size, "W": frame_size, "S": state_size}
    arrays = sum(math.prod(a.shape_for(sizes)) * np.dtype(a.dtype).itemsize for a in schema.SEQUENCE.arrays)
    return sequences * (arrays + 1024) + _EXPERIENCE_OVERHEAD


@decoder("experience")
def decode_experience(
    payload: bytes,
    *,
    seq_len: int,
    frame_size: int,
    state_size: int,
    num_actions: int | None = None,
) -> ExperienceMsg:
    """Rebuild and validate every sequence (:meth:`Sequence.validate`); WireError on anything wrong. The
    receiver compares ``scenario`` with its own (none named: basic)."""
    obj = _unpack(payload, "experience", experience_limit(seq_len, frame_size, state_size))
    fields = {f.name: f for f in schema.EXPERIENCE.fields if isinstance(f, schema.Scalar)}
    actor = _read(obj, fields["actor"], "experience")
    sent = _read(obj, fields["time"], "experience")
    played = _read(obj, fields["scenario"], "experience")
    raw = _read(obj, fields["sequences"], "experience")
    actions = NUM_ACTIONS if num_actions is None else num_actions
    seqs = []
    for i, item in enumerate(raw):
        what = f"experience.sequences[{i}]"
        if not isinstance(item, dict):
            raise WireError(f"{what}: expected a map, got {type(item).__name__}")
        seq = Sequence(**_read_all(item, schema.SEQUENCE, what))
        try:
            seq.validate(seq_len, frame_size, state_size, actions)
        except ValueError as exc:
            raise WireError(f"{what}: {exc}") from None
        seqs.append(seq)
    return ExperienceMsg(actor, seqs, sent, played)


# --------------------------------------------------------------------------------------------- weights


class WeightsMsg(NamedTuple):
    version: int
    model_name: str
    digest: str
    tensors: dict[str, np.ndarray]
    sent_time: float = 0.0
    scenario: str = "basic"  # the scenario the weights were trained on (a message without one: basic)
    epoch: str = ""  # the learner start that published them ("" from a learner that had no epoch)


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


def encode_weights(
    version: int, model_name: str, tensors: dict[str, np.ndarray], scenario: str = "basic", epoch: str = ""
) -> bytes:
    """Versioned weights with their digest (tensors: e.g. a state_dict moved to numpy), for the model
    ``model_name`` trained on ``scenario``, by the learner start ``epoch`` (:data:`EPOCH_RE`)."""
    if isinstance(version, bool) or not isinstance(version, int | np.integer) or version < 0:
        raise ValueError(f"weights: version must be an int >= 0, got {version!r}")
    if not isinstance(epoch, str) or not EPOCH_RE.fullmatch(epoch):
        raise ValueError(f"weights: epoch must be up to 64 lowercase hex digits, got {epoch!r:.80}")
    if not tensors or len(tensors) > MAX_TENSORS:
        raise ValueError(f"weights: expected 1 to {MAX_TENSORS} tensors, got {len(tensors)}")
    values = {
        "version": int(version),
        "model": str(model_name),
        "scenario": str(scenario),
        "epoch": epoch,
        "digest": weights_digest(tensors),
        "time": time.time(),
        "tensors": {str(k): _pack_array(f"tensors[{k}]", v) for k, v in tensors.items()},
    }
    return _packed(schema.WEIGHTS, values)


# Weights fields added within schema version 1: a message may leave them out (an older learner's).
WEIGHTS_ADDED: frozenset[str] = schema.WEIGHTS.added
# A learner epoch: lowercase hex, at most 64 digits ("" only from a learner that had none).
EPOCH_RE = re.compile(r"[0-9a-f]{0,64}")


@decoder("weights")
def decode_weights(
    payload: bytes,
    *,
    model_name: str,
    scenario: str = "basic",
    expected: Mapping[str, tuple[tuple[int, ...], str]] | None = None,
    max_bytes: int = MAX_WEIGHTS_BYTES,
) -> WeightsMsg:
    """Check model, scenario (none named: basic), epoch (hex; a message without one has the epoch ""),
    digest, names, shapes, dtypes and finiteness; WireError on anything wrong."""
    obj = _unpack(payload, "weights", max_bytes)
    field = schema.WEIGHTS.scalar
    version = _read(obj, field("version"), "weights")
    model = _read(obj, field("model"), "weights")
    if model != model_name:
        raise WireError(f"weights: for model {model!r}, this process runs {model_name!r}")
    sent_for = _read(obj, field("scenario"), "weights")
    if sent_for != scenario:
        raise WireError(f"weights v{version}: for scenario {sent_for!r}, this process runs {scenario!r}")
    epoch = _read(obj, field("epoch"), "weights")
    digest = _read(obj, field("digest"), "weights")
    sent = _read(obj, field("time"), "weights")
    tensors = _read(obj, field("tensors"), "weights")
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
    return WeightsMsg(version, model, digest, tensors, sent, sent_for, epoch)


# --------------------------------------------------------------------------------------------- preview

MAX_PREVIEW_BYTES = 256 * 1024
MAX_PREVIEW_SIDE = 512
_PREVIEW_FRAME = schema.PREVIEW.array("frame")


def _preview_frame_ok(frame: np.ndarray) -> bool:
    sides_ok = all(1 <= d <= MAX_PREVIEW_SIDE for d in frame.shape)
    return frame.dtype.name == _PREVIEW_FRAME.dtype and frame.ndim == len(_PREVIEW_FRAME.shape) and sides_ok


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
    if not 1 <= len(q) <= schema.MAX_PREVIEW_ACTIONS or not 0 <= int(p.action) < len(q):
        raise ValueError(f"preview: action {p.action} with {len(q)} Q-values")
    if p.mode not in ("train", "eval"):
        raise ValueError(f"preview: mode must be 'train' or 'eval', got {p.mode!r}")
    values = {
        "actor": p.actor,
        "env": int(p.env),
        "mode": p.mode,
        "action": int(p.action),
        "q": q,
        "policy_version": int(p.policy_version),
        "time": float(p.time),
        "frame": _pack_array("preview.frame", frame),
    }
    return _packed(schema.PREVIEW, values)


@decoder("preview")
def decode_preview(payload: bytes, *, frame_size: int | None = None) -> Preview:
    """Check every field (frame uint8 [H, W], [frame_size]^2 if given; action < len(q)); WireError if bad."""
    obj = _unpack(payload, "preview", MAX_PREVIEW_BYTES)
    frame = _unpack_array("preview.frame", _need(obj, "frame", "preview"))
    got = f"{frame.dtype.name}{list(frame.shape)}"
    if not _preview_frame_ok(frame):
        raise WireError(f"preview.frame: expected uint8 [H, W] (sides <= {MAX_PREVIEW_SIDE}), got {got}")
    if frame_size is not None and frame.shape != _PREVIEW_FRAME.shape_for({"H": frame_size, "W": frame_size}):
        raise WireError(f"preview.frame: {got}, this run's frames are {frame_size}x{frame_size}")
    field = schema.PREVIEW.scalar
    q = _read(obj, field("q"), "preview")
    return Preview(
        actor=_read(obj, field("actor"), "preview"),
        frame=frame,
        action=_read(obj, field("action"), "preview", {"Q": len(q)}),
        q=q,
        mode=_read(obj, field("mode"), "preview"),
        env=_read(obj, field("env"), "preview"),
        policy_version=_read(obj, field("policy_version"), "preview"),
        time=_read(obj, field("time"), "preview"),
    )


# --------------------------------------------------------------------------------------------- steps
# Per-step messages of the remote-inference mode: a thin actor sends one ObsMsg per agent step (the
# current frame plus the reward and end flags that the previous action led to) and gets one ActionMsg
# back. numpy and msgpack only: the actor that sends these needs neither torch nor ncps.

MAX_STEP_BYTES = 256 * 1024
_MAX_ACTION_BYTES = 4096


@dataclass(frozen=True, slots=True)
class ObsMsg:
    actor: str
    index: int  # the actor's index among num_actors (its exploration temperature)
    num_actors: int
    step: int  # the actor's step counter: replies are matched on it
    obs: np.ndarray  # uint8 [H, W], the frame to act on
    reset: bool  # obs is the first frame of a new episode (nothing to record for the last action)
    reward: float  # what the previous action earned (ignored when reset)
    terminated: bool  # the previous action ended the episode (then obs is its last frame; no action used)
    truncated: bool
    mode: str  # "train" or "eval" (greedy)


@dataclass(frozen=True, slots=True)
class ActionMsg:
    actor: str
    step: int
    action: int
    policy_version: int
    temperature: float


def encode_obs(m: ObsMsg) -> bytes:
    check_name("actor", m.actor)
    values = {
        "actor": m.actor,
        "index": int(m.index),
        "num_actors": int(m.num_actors),
        "step": int(m.step),
        "obs": _pack_array("obs", m.obs),
        "reset": bool(m.reset),
        "reward": float(m.reward),
        "terminated": bool(m.terminated),
        "truncated": bool(m.truncated),
        "mode": m.mode,
    }
    return _packed(schema.OBS, values)


@decoder("obs")
def decode_obs(payload: object, frame_size: int) -> ObsMsg:
    o = _unpack(payload, "obs", MAX_STEP_BYTES)
    spec = schema.OBS.array("obs")
    frame = _unpack_array("obs.obs", _need(o, "obs", "obs"))
    _check_frame("obs.obs", frame, spec, spec.shape_for({"H": frame_size, "W": frame_size}))
    got = _read_all(o, schema.OBS, "obs", done={"obs": frame})
    if got["index"] >= got["num_actors"]:
        raise WireError(f"obs.index: {got['index']} is not below num_actors {got['num_actors']}")
    got["truncated"] = got["truncated"] and not got["terminated"]
    return ObsMsg(**got)


def encode_action(m: ActionMsg) -> bytes:
    values = {
        "actor": m.actor,
        "step": int(m.step),
        "action": int(m.action),
        "policy_version": int(m.policy_version),
        "temperature": float(m.temperature),
    }
    return _packed(schema.ACTION, values)


@decoder("action")
def decode_action(payload: object, num_actions: int = NUM_ACTIONS) -> ActionMsg:
    o = _unpack(payload, "action", _MAX_ACTION_BYTES)
    return ActionMsg(**_read_all(o, schema.ACTION, "action", {"A": num_actions}))


# --------------------------------------------------------------------------------------------- JSON
# The fields and their checks are common.wire.schema's; here only the framing: size, UTF-8, v and kind.


def _reject_constant(name: str) -> float:
    raise WireError(f"JSON constant {name} is not allowed")


def _json_obj(payload: object, kind: str) -> dict[str, Any]:
    """The payload as a JSON object with a good header (the summary's lenient decode, error messages)."""
    data = _as_bytes(payload, kind, MAX_JSON_BYTES)
    return _check_header(json.loads(data.decode("utf-8"), parse_constant=_reject_constant), kind)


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


_DECODERS: dict[type, msgspec.json.Decoder[Any]] = {}


def _json_decoder(cls: type[Message]) -> msgspec.json.Decoder[Any]:
    if cls not in _DECODERS:
        _DECODERS[cls] = msgspec.json.Decoder(wire_type(cls))
    return _DECODERS[cls]


def _checked(cls: type[_M], wired: Any) -> _M:
    """The message of a decoded wire twin (``v`` and ``kind`` checked): its fields in order."""
    if wired.v != schema.SCHEMA_VERSION:
        raise WireError(f"{cls.kind}: schema version {wired.v}, this build speaks {schema.SCHEMA_VERSION}")
    if wired.kind != cls.kind:
        raise WireError(f"expected a {cls.kind!r} message, got kind {wired.kind!r:.40}")
    return cls(*msgspec.structs.astuple(wired)[2:])


def _encode_message(message: Message) -> bytes:
    """Checked by the model (a producer's bug fails loudly at the producer, as ValueError), then JSON
    text as json.dumps writes it (the bytes other Zenoh clients have always read)."""
    cls = type(message)
    body = _finite_or_none({name: getattr(message, name) for name in cls.__struct_fields__})
    body = {"v": schema.SCHEMA_VERSION, "kind": cls.kind, **body}
    try:
        checked: Any = msgspec.convert(body, wire_type(cls), strict=True)
    except msgspec.ValidationError as exc:
        raise ValueError(f"{cls.kind}: {exc}") from None
    out = msgspec.structs.asdict(checked)  # as the model has them: an int given for a float is a float
    return json.dumps(out, allow_nan=False, separators=(",", ":")).encode()


def _decode_message(payload: object, cls: type[_M]) -> _M:
    data = _as_bytes(payload, cls.kind, MAX_JSON_BYTES)
    try:
        return _checked(cls, _json_decoder(cls).decode(data))
    except msgspec.ValidationError as exc:
        _json_obj(data, cls.kind)  # a bad header (version, kind) says so first
        raise WireError(f"{cls.kind}: {exc}") from None


@decoder("episode", "JSON")
def episode_from_dict(obj: Mapping[str, Any]) -> schema.EpisodeRecord:
    """An EpisodeRecord from already-typed values (a parsed CSV row), with the decoder's checks."""
    header = {"v": schema.SCHEMA_VERSION, "kind": schema.EpisodeRecord.kind}
    try:
        return _checked(
            schema.EpisodeRecord,
            msgspec.convert({**obj, **header}, wire_type(schema.EpisodeRecord), strict=True),
        )
    except msgspec.ValidationError as exc:
        raise WireError(f"episode: {exc}") from None


def encode_episode(record: schema.EpisodeRecord) -> bytes:
    return _encode_message(record)


@decoder("episode", "JSON")
def decode_episode(payload: bytes) -> schema.EpisodeRecord:
    return _decode_message(payload, schema.EpisodeRecord)


def encode_stats(stats: schema.LearnerStats) -> bytes:
    """NaN/inf in the optional figures (a diverged loss) travel as null; elsewhere they raise ValueError."""
    return _encode_message(stats)


@decoder("stats", "JSON")
def decode_stats(payload: bytes) -> schema.LearnerStats:
    return _decode_message(payload, schema.LearnerStats)


def encode_pace(pace: schema.Pace) -> bytes:
    return _encode_message(pace)


@decoder("pace", "JSON")
def decode_pace(payload: bytes) -> schema.Pace:
    """WireError on anything malformed; an actor then ignores it (counted) and keeps its last word."""
    return _decode_message(payload, schema.Pace)


def encode_heartbeat(beat: schema.Heartbeat) -> bytes:
    return _encode_message(beat)


@decoder("heartbeat", "JSON")
def decode_heartbeat(payload: bytes) -> schema.Heartbeat:
    return _decode_message(payload, schema.Heartbeat)


def summary_json(summary: Mapping[str, Any], indent: int | None = None) -> str:
    """The summary as JSON text with its header; NaN/inf become null."""
    body = {"v": schema.SCHEMA_VERSION, "kind": "summary", **_finite_or_none(dict(summary))}
    return json.dumps(body, allow_nan=False, indent=indent, separators=None if indent else (",", ":"))


def encode_summary(summary: Mapping[str, Any]) -> bytes:
    return summary_json(summary).encode()


@decoder("summary", "JSON")
def decode_summary(payload: bytes) -> dict[str, Any]:
    """The summary as a plain dict (without ``v`` and ``kind``), any fields; checked: decode_summary_model."""
    obj = _json_obj(payload, "summary")
    return {k: v for k, v in obj.items() if k not in ("v", "kind")}


@decoder("summary", "JSON")
def decode_summary_model(payload: bytes) -> schema.Summary:
    """The summary as :class:`common.wire.schema.Summary`, every field checked (what up and watch read)."""
    return _decode_message(payload, schema.Summary)


def summary_model(summary: Mapping[str, Any]) -> schema.Summary:
    """A summary dict (metrics.build_summary's, or summary.json's) as a checked Summary; WireError if not."""
    return decode_summary_model(encode_summary(summary))
