"""Per-step messages of the remote-inference mode (the paper's State -> AI -> State loop).

A thin actor sends one :class:`ObsMsg` per agent step — the current frame plus the reward and end
flags that the previous action led to — and gets one :class:`ActionMsg` back. numpy and msgpack only:
the actor that sends these needs neither torch nor ncps.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack
import numpy as np

from common.wire.codec import (
    SCHEMA_VERSION,
    WireError,
    _bool,
    _float,
    _int,
    _mode,
    _name,
    _need,
    _pack_array,
    _unpack,
    _unpack_array,
    decoder,
)
from common.wire.keys import check_name

MAX_STEP_BYTES = 256 * 1024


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
    return msgpack.packb(
        {
            "v": SCHEMA_VERSION,
            "kind": "obs",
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
        },
        use_bin_type=True,
    )


@decoder("obs")
def decode_obs(payload: object, frame_size: int) -> ObsMsg:
    o = _unpack(payload, "obs", MAX_STEP_BYTES)
    frame = _unpack_array("obs.obs", _need(o, "obs", "obs"))
    if frame.dtype != np.uint8 or frame.shape != (frame_size, frame_size):
        raise WireError(
            f"obs.obs: expected uint8 [{frame_size}, {frame_size}], got {frame.dtype} {frame.shape}"
        )
    index = _int(_need(o, "index", "obs"), "obs.index", 0, 4096)
    num = _int(_need(o, "num_actors", "obs"), "obs.num_actors", 1, 4096)
    if index >= num:
        raise WireError(f"obs.index: {index} is not below num_actors {num}")
    term = _bool(_need(o, "terminated", "obs"), "obs.terminated")
    trunc = _bool(_need(o, "truncated", "obs"), "obs.truncated")
    return ObsMsg(
        actor=_name(_need(o, "actor", "obs"), "obs.actor"),
        index=index,
        num_actors=num,
        step=_int(_need(o, "step", "obs"), "obs.step"),
        obs=frame,
        reset=_bool(_need(o, "reset", "obs"), "obs.reset"),
        reward=_float(_need(o, "reward", "obs"), "obs.reward"),
        terminated=term,
        truncated=trunc and not term,
        mode=_mode(_need(o, "mode", "obs"), "obs.mode"),
    )


def encode_action(m: ActionMsg) -> bytes:
    return msgpack.packb(
        {
            "v": SCHEMA_VERSION,
            "kind": "action",
            "actor": m.actor,
            "step": int(m.step),
            "action": int(m.action),
            "policy_version": int(m.policy_version),
            "temperature": float(m.temperature),
        },
        use_bin_type=True,
    )


@decoder("action")
def decode_action(payload: object, num_actions: int = 3) -> ActionMsg:
    o = _unpack(payload, "action", 4096)
    return ActionMsg(
        actor=_name(_need(o, "actor", "action"), "action.actor"),
        step=_int(_need(o, "step", "action"), "action.step"),
        action=_int(_need(o, "action", "action"), "action.action", 0, num_actions - 1),
        policy_version=_int(_need(o, "policy_version", "action"), "action.policy_version"),
        temperature=_float(_need(o, "temperature", "action"), "action.temperature"),
    )
