"""``ncpdoom bench messages``: why common/wire/schema.py is msgspec, measured.

For the JSON messages (episode, heartbeat, learner stats) it times, side by side in one run
(:func:`services.bench.shared.interleave`), the hand-written decoder that the models replaced (the
checks of ``common/codec.py`` at ``--baseline``, loaded from git), today's decoder (msgspec Structs,
:mod:`common.wire.schema`), and the same checks as pydantic v2 strict models (``model_validate_json``;
defined below for the measure only). For the experience path, which stays hand-written msgpack, it
times ``decode_experience`` of the baseline against today's, to show that it did not regress; and the
JSON encoders, old against new (the new one checks through the model, then writes the same bytes).
Every side decodes the same payload, checked to give the same values. ``--json FILE`` writes the figures
(docs/perf/messages.json). It needs the git history (the baseline is read with ``git show``).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import subprocess
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field

from common.config import Config
from common.wire import codec
from common.wire.keys import NAME_PATTERN
from common.wire.schema import EpisodeRecord, Heartbeat, LearnerStats
from services.bench.shared import format_table, interleave, machine

ROOT = Path(__file__).resolve().parents[2]
BASELINE = "aad61b2"  # the last commit with the hand-written JSON checks (_SPECS)


def load_baseline(rev: str) -> types.ModuleType:
    """common/codec.py as it was at ``rev``, imported as a module of its own (``wire_before``)."""
    source = subprocess.run(
        ["git", "show", f"{rev}:common/codec.py"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout
    spec = importlib.util.spec_from_loader("wire_before", loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["wire_before"] = module  # its dataclasses look their module up
    exec(compile(source, f"{rev}:common/codec.py", "exec"), module.__dict__)
    return module


# ------------------------------------------------------------------------- the pydantic candidate
# The checks of common/wire/schema.py written as pydantic strict models (the candidate not chosen).

_Count = Annotated[int, Field(ge=0, le=2**63 - 1)]
_Name = Annotated[str, Field(pattern=NAME_PATTERN.replace(r"\Z", "$"))]
_STRICT = ConfigDict(strict=True, allow_inf_nan=False, frozen=True)


class _Header(BaseModel):
    model_config = _STRICT
    v: Literal[1]


class PydEpisode(_Header):
    kind: Literal["episode"]
    actor: _Name
    episode: _Count
    success: bool
    steps: _Count
    tics: _Count
    score: float
    policy_version: _Count
    mode: Literal["train", "eval"]
    noise_sigma: float
    aborted: bool
    temperature: float
    time: float


class PydHeartbeat(_Header):
    kind: Literal["heartbeat"]
    role: _Name
    id: _Name
    time: float
    env_steps: _Count
    steps_per_s: float
    episodes: _Count
    policy_version: _Count
    buffered: _Count
    dropped: _Count
    rejected_messages: _Count
    held: bool = False


class PydStats(_Header):
    kind: Literal["stats"]
    updates: _Count
    updates_per_s: float
    samples_per_s: float
    env_steps: _Count
    loss: float | None
    mean_q: float | None
    replay_size: _Count
    policy_version: _Count
    policy_lag: float | None
    rejected_messages: _Count
    dropped_messages: _Count
    time: float
    device: Annotated[str, Field(max_length=128)]
    stale_sequences: _Count
    replay_ratio: float | None = None
    replay_ratio_target: float | None = None
    actors_held: bool = False
    held_share: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    holds: _Count = 0


# ------------------------------------------------------------------------- the measure


def json_cases(before: types.ModuleType) -> dict[str, dict[str, Any]]:
    """kind -> (payload, the three decoders) for the JSON messages."""
    episode = EpisodeRecord("actor-0", 12, True, 31, 124, 71.0, 40, "train", 0.0, False, 2.5, 1.7e9)
    beat = Heartbeat("actor", "actor-0", 1.7e9, 12_345, 480.5, 12, 40, 3, 0, 0, False)
    stats = LearnerStats(
        updates=5000, updates_per_s=21.5, samples_per_s=3440.0, env_steps=250_000, loss=0.0123,
        mean_q=4.56, replay_size=20_000, policy_version=50, policy_lag=1.5, device="cpu (1 threads)",
        replay_ratio=1.02, replay_ratio_target=1.0, held_share=0.25, holds=7, time=1.7e9,
    )  # fmt: skip

    def old(message: Any) -> Any:  # the same values as the baseline's dataclass
        return getattr(before, type(message).__name__)(*msgspec.structs.astuple(message))

    return {
        "episode": {
            "encode_hand": lambda: before.encode_episode(old(episode)),
            "encode_now": lambda: codec.encode_episode(episode),
            "payload": codec.encode_episode(episode),
            "hand": before.decode_episode,
            "msgspec": codec.decode_episode,
            "pydantic": PydEpisode.model_validate_json,
        },
        "heartbeat": {
            "encode_hand": lambda: before.encode_heartbeat(old(beat)),
            "encode_now": lambda: codec.encode_heartbeat(beat),
            "payload": codec.encode_heartbeat(beat),
            "hand": before.decode_heartbeat,
            "msgspec": codec.decode_heartbeat,
            "pydantic": PydHeartbeat.model_validate_json,
        },
        "stats": {
            "encode_hand": lambda: before.encode_stats(old(stats)),
            "encode_now": lambda: codec.encode_stats(stats),
            "payload": codec.encode_stats(stats),
            "hand": before.decode_stats,
            "msgspec": codec.decode_stats,
            "pydantic": PydStats.model_validate_json,
        },
    }


def experience_case() -> tuple[bytes, dict[str, int]]:
    """One actor message of the default geometry: 16 sequences of 10 steps of 85x85 frames."""
    from common.sequences import Sequence

    rng = np.random.default_rng(0)
    t, f, s = 10, 85, 64
    seqs = [
        Sequence(
            obs=rng.integers(0, 256, (t + 1, f, f), dtype=np.uint8),
            actions=rng.integers(0, 3, t).astype(np.uint8),
            rewards=rng.standard_normal(t).astype(np.float32),
            terminated=np.zeros(t, bool),
            truncated=np.zeros(t, bool),
            mask=np.ones(t, bool),
            state=rng.standard_normal(s).astype(np.float32),
            first=False,
            policy_version=3,
        )
        for _ in range(16)
    ]
    return codec.encode_experience("actor-0", seqs), {"seq_len": t, "frame_size": f, "state_size": s}


def same(a: Any, b: Any) -> bool:
    fields = type(b).__struct_fields__ if hasattr(type(b), "__struct_fields__") else ()
    return all(getattr(a, n) == getattr(b, n) for n in fields)


def run(rev: str, rounds: int, round_s: float) -> dict[str, Any]:
    before = load_baseline(rev)
    results: dict[str, Any] = {}
    for kind, case in json_cases(before).items():
        payload = case["payload"]
        now = case["msgspec"](payload)
        if not same(case["hand"](payload), now) or not same(case["pydantic"](payload), now):
            raise AssertionError(f"{kind}: the decoders disagree")
        sides: dict[str, Callable[[], Any]] = {
            side: functools.partial(case[side], payload) for side in ("hand", "msgspec", "pydantic")
        }
        timings = interleave(sides, rounds=rounds, round_s=round_s)
        hand = timings["hand"].wall_s
        if case["encode_hand"]() != case["encode_now"]():
            raise AssertionError(f"{kind}: the encoders write different bytes")
        enc = interleave(
            {"hand": case["encode_hand"], "now": case["encode_now"]}, rounds=rounds, round_s=round_s
        )
        results[kind] = {
            "bytes": len(payload),
            **{f"{side}_us": t.wall_s * 1e6 for side, t in timings.items()},
            **{f"{side}_cpu_us": t.cpu_s * 1e6 for side, t in timings.items()},
            "msgspec_speedup": hand / timings["msgspec"].wall_s,
            "pydantic_speedup": hand / timings["pydantic"].wall_s,
            "msgspec_speedup_cpu": timings["hand"].cpu_s / timings["msgspec"].cpu_s,
            "pydantic_speedup_cpu": timings["hand"].cpu_s / timings["pydantic"].cpu_s,
            "encode_hand_us": enc["hand"].wall_s * 1e6,
            "encode_now_us": enc["now"].wall_s * 1e6,
            "encode_now_over_hand": enc["now"].wall_s / enc["hand"].wall_s,
            "encode_now_over_hand_cpu": enc["now"].cpu_s / enc["hand"].cpu_s,
        }
    payload, geom = experience_case()
    a, b = before.decode_experience(payload, **geom), codec.decode_experience(payload, **geom)
    if len(a.sequences) != len(b.sequences) or not np.array_equal(a.sequences[0].obs, b.sequences[0].obs):
        raise AssertionError("experience: the decoders disagree")
    timings = interleave(
        {
            "before": lambda: before.decode_experience(payload, **geom),
            "after": lambda: codec.decode_experience(payload, **geom),
        },
        rounds=rounds,
        round_s=round_s,
    )
    results["experience"] = {
        "bytes": len(payload),
        "before_us": timings["before"].wall_s * 1e6,
        "after_us": timings["after"].wall_s * 1e6,
        "after_over_before": timings["after"].wall_s / timings["before"].wall_s,
        "before_cpu_us": timings["before"].cpu_s * 1e6,
        "after_cpu_us": timings["after"].cpu_s * 1e6,
        "after_over_before_cpu": timings["after"].cpu_s / timings["before"].cpu_s,
    }
    return {
        "benchmark": "messages",
        "baseline": rev,
        "rounds": rounds,
        "round_s": round_s,
        "machine": {**machine(), "msgspec": msgspec.__version__, "pydantic": pydantic.VERSION},
        "results": results,
    }


def bench(args: argparse.Namespace, cfg: Config) -> tuple[dict[str, Any], str]:
    rounds = args.rounds or (3 if args.quick else 31)
    round_s = args.seconds or (0.01 if args.quick else 0.1)
    report = run(args.baseline or BASELINE, rounds, round_s)
    results = report["results"]
    json_kinds = [k for k in results if k != "experience"]
    decode_cols = ("bytes", "hand_us", "msgspec_us", "pydantic_us", "msgspec_speedup")
    rows: list[list[Any]] = [[k, *(results[k][c] for c in decode_cols)] for k in json_kinds]
    header = ["decode", "bytes", "hand µs", "msgspec µs", "pydantic µs", "hand/msgspec"]
    tables = [format_table(header, rows)]
    encode_cols = ("encode_hand_us", "encode_now_us", "encode_now_over_hand")
    rows = [[k, *(results[k][c] for c in encode_cols)] for k in json_kinds]
    tables.append(format_table(["encode", "hand µs", "now µs", "now/hand"], rows))
    r = results["experience"]
    rows = [["experience", r["bytes"], r["before_us"], r["after_us"], r["after_over_before"]]]
    tables.append(format_table(["decode", "bytes", "before µs", "after µs", "after/before"], rows))
    # The ratio: the experience path's decode time after over before (must not regress: about 1).
    report["name"] = "messages"
    report["ratio"] = r["after_over_before_cpu"]
    return report, "\n\n".join(tables)
