"""Every message, declared once: its fields, their checks and their documentation.

Every message that travels as JSON (episode, learner stats, pace, heartbeat, the monitor's summary) is
a frozen :class:`msgspec.Struct` here. A field's annotation is the whole contract: its type, its range
(``msgspec.Meta``: integers in [0, 2**63), finite floats, shares in [0, 1], key-safe names) and its
``description``. ``common.wire.codec`` frames and bounds the payloads and uses :func:`wire_type` to
decode them. msgspec rather than pydantic: it decodes these messages faster (docs/performance.md,
``ncpdoom bench messages``), and its Structs take positional arguments.

Every message that travels as msgpack (experience, weights, preview, obs, action) is a :class:`Binary`
here: its fields in wire order, each a :class:`Scalar` (type, bounds, meaning) or an :class:`Array`
(dtype, and shape in terms of the receiver's geometry, :data:`DIMS`). The codec writes and reads those
fields, :meth:`common.sequences.Sequence.validate` checks a sequence's arrays against :data:`SEQUENCE`.

docs/keys.md's message tables are rendered from both (:mod:`common.wire.docs`); nothing else spells a
field.
"""

from __future__ import annotations

import functools
import re
import time
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Union, get_args, get_origin, get_type_hints

import msgspec

from common.wire.keys import NAME_PATTERN

SCHEMA_VERSION = 1
_MAX_INT = 2**63 - 1
_MAX_FLOAT = 1.7976931348623157e308  # bounds reject NaN and infinity: a comparison with NaN is false


def _doc(text: str, **meta: Any) -> msgspec.Meta:
    return msgspec.Meta(description=text, **meta)


# The field types: each check exactly once. ``Annotated[X, _doc(...)]`` adds a field's meaning to them.
Count = Annotated[int, msgspec.Meta(ge=0, le=_MAX_INT)]  # an integer >= 0 (never a bool)
Finite = Annotated[float, msgspec.Meta(ge=-_MAX_FLOAT, le=_MAX_FLOAT)]  # a finite number
Share = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]  # a share in [0, 1]
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=_MAX_FLOAT)]
Name = Annotated[str, msgspec.Meta(pattern=NAME_PATTERN)]  # one key chunk (common.wire.keys.check_name)
Mode = Literal["train", "eval"]


class Message(msgspec.Struct, frozen=True):
    """A JSON message: ``kind`` is its ``"kind"`` on the wire; ``added`` are the fields added within
    schema version 1, which a message may leave out (an older sender): every other field is required
    on the wire, whatever default it has for a producer."""

    kind: ClassVar[str]
    added: ClassVar[frozenset[str]] = frozenset()


class EpisodeRecord(Message, frozen=True):
    """One finished episode, as an actor reports it (one row of episodes.csv)."""

    kind: ClassVar[str] = "episode"
    added: ClassVar[frozenset[str]] = frozenset({"kills", "health", "scenario"})

    actor: Annotated[Name, _doc("the actor (equals `<actor>` in the key, else refused)")]
    episode: Annotated[Count, _doc("the actor's episode counter")]
    success: Annotated[
        bool,
        _doc(
            "the scenario's success rule (common/scenarios.py): basic, the monster killed before the "
            "time limit"
        ),
    ]
    steps: Annotated[Count, _doc("agent steps (actions)")]
    tics: Annotated[Count, _doc("game tics (steps × frame skip, at most the episode limit: basic 300)")]
    score: Annotated[Finite, _doc("the game's score (basic: +101 for the kill, −1 per tic, −5 per shot)")]
    policy_version: Annotated[
        Count, _doc("weights version that played it (the oldest, if it changed mid-episode)")
    ]
    mode: Annotated[Mode, _doc("exploring, or greedy evaluation")]
    noise_sigma: Annotated[Finite, _doc("std of the pixel noise on the 0-255 frames")] = 0.0
    aborted: Annotated[
        bool, _doc("cut short (engine crash, shutdown): counted apart, neither success nor failure")
    ] = False
    temperature: Annotated[Finite, _doc("Boltzmann temperature (0 for evaluation)")] = 0.0
    time: Annotated[Finite, _doc("unix s: end of the episode")] = msgspec.field(default_factory=time.time)
    kills: Annotated[Count, _doc("monsters killed (the game's KILLCOUNT)")] = 0
    health: Annotated[Finite, _doc("the player's HEALTH at the end (0 or below: dead)")] = 0.0
    scenario: Annotated[
        Name,
        _doc(
            "the scenario played (`env.scenario`); the monitor refuses an episode of another scenario than "
            "its run's (counted as a rejected message, kept out of every figure)"
        ),
    ] = "basic"


class LearnerStats(Message, frozen=True):
    """The learner's figures, published about once a second."""

    kind: ClassVar[str] = "stats"
    added: ClassVar[frozenset[str]] = frozenset(
        {
            "replay_ratio",
            "replay_ratio_target",
            "actors_held",
            "held_share",
            "holds",
            "nonfinite_sequences",
            "skipped_updates",
            "reject_reasons",
            "dropped_oversize",
        }
    )

    updates: Annotated[Count, _doc("gradient updates since the run started")] = 0
    updates_per_s: Annotated[Finite, _doc("recent rate")] = 0.0
    samples_per_s: Annotated[Finite, _doc("sequence-steps trained per second")] = 0.0
    env_steps: Annotated[Count, _doc("environment steps received")] = 0
    loss: Annotated[Finite | None, _doc("recent mean loss (null before the first update)")] = None
    mean_q: Annotated[Finite | None, _doc("recent mean Q-value (null before the first update)")] = None
    replay_size: Annotated[Count, _doc("sequences in replay")] = 0
    policy_version: Annotated[Count, _doc("the latest published weights version")] = 0
    policy_lag: Annotated[
        Finite | None,
        _doc("mean of (learner version − sequence `policy_version`) over recently received sequences"),
    ] = None
    rejected_messages: Annotated[
        Count, _doc("messages the learner refused, malformed or out of bounds (by reason: `reject_reasons`)")
    ] = 0
    dropped_messages: Annotated[
        Count,
        _doc(
            "experience messages dropped unread: over the size limit (`dropped_oversize`), or because the "
            "ingest queue was full, by count or bytes (the oldest first)"
        ),
    ] = 0
    time: Annotated[Finite, _doc("unix s: when it was sent")] = msgspec.field(default_factory=time.time)
    device: Annotated[
        str,
        msgspec.Meta(max_length=128),
        _doc('where the learner trains, e.g. "cpu (1 threads)" or "cuda:0 (NVIDIA H100)"'),
    ] = "cpu"
    stale_sequences: Annotated[
        Count,
        _doc(
            "sequences refused because their `policy_version` lagged the learner's by more than "
            "`learn.max_policy_lag` (100; 0: no limit)"
        ),
    ] = 0
    replay_ratio: Annotated[
        Finite | None,
        _doc(
            "achieved replay ratio: sequence-steps trained per env step received, over the last 30 s "
            "(null before any)"
        ),
    ] = None
    replay_ratio_target: Annotated[Finite | None, _doc("`learn.replay_ratio`")] = None
    actors_held: Annotated[bool, _doc("the learner tells the actors to hold now")] = False
    held_share: Annotated[Share, _doc("share of the last stats period it told them to hold")] = 0.0
    holds: Annotated[Count, _doc("holds begun since this learner started")] = 0
    nonfinite_sequences: Annotated[
        Count,
        _doc(
            "sequences dropped from replay because their learning step was not finite (a target, "
            "Q-value or TD error), since this learner started"
        ),
    ] = 0
    skipped_updates: Annotated[
        Count, _doc("batches trained on with no update: their loss, gradient or TD errors were not finite")
    ] = 0
    reject_reasons: Annotated[
        dict[str, Count],
        _doc(
            "reason → count of the learner's refusals since it started (`experience`: malformed; "
            "`experience reward`, `experience state`, `experience future version`: out of the run's "
            "bounds, common/wire/admission.py)"
        ),
    ] = msgspec.field(default_factory=dict)
    dropped_oversize: Annotated[
        Count, _doc("of `dropped_messages`: over the experience decoder's size limit, dropped unread")
    ] = 0


class Pace(Message, frozen=True):
    """The learner's word to the actors (``ai/pace``, about 10 Hz and at once on a change): hold or run.

    ``hold`` is all an actor acts on; the rest is for people and the monitor."""

    kind: ClassVar[str] = "pace"

    hold: Annotated[bool, _doc("actors must stop stepping their games (the only field an actor acts on)")]
    learning: Annotated[bool, _doc("replay holds `replay.min_size` sequences: the limiter is active")] = False
    excess_steps: Annotated[
        Finite,
        _doc("env steps received beyond what was trained at the target (negative: the learner is ahead)"),
    ] = 0.0
    replay_ratio: Annotated[Finite | None, _doc("achieved over the last 30 s")] = None
    target: Annotated[Positive, _doc("`learn.replay_ratio`")] = 1.0
    time: Annotated[
        Finite, _doc("unix s: when it was sent (for people: actors time it on their own clock)")
    ] = msgspec.field(default_factory=time.time)


class Heartbeat(Message, frozen=True):
    """An application heartbeat: a hung process keeps its liveliness token but stops sending these."""

    kind: ClassVar[str] = "heartbeat"
    added: ClassVar[frozenset[str]] = frozenset({"held"})

    role: Annotated[Name, _doc("the sender's role (equals `<role>` in the key)")]
    id: Annotated[Name, _doc("the sender's id (equals `<id>` in the key)")]
    time: Annotated[Finite, _doc("unix s: when it was sent")] = msgspec.field(default_factory=time.time)
    env_steps: Annotated[Count, _doc("environment steps since the process started (actors)")] = 0
    steps_per_s: Annotated[Finite, _doc("its recent rate of environment steps")] = 0.0
    episodes: Annotated[Count, _doc("episodes it finished since it started")] = 0
    policy_version: Annotated[Count, _doc("the weights version it acts with")] = 0
    buffered: Annotated[
        Count,
        _doc(
            "actors: experience sequences held back because no learner's token is present "
            "(at most `actor.buffer_sequences`)"
        ),
    ] = 0
    dropped: Annotated[
        Count,
        _doc(
            "actors: the oldest of those dropped to stay within that bound, since it started; infer: "
            "observations dropped unread (over the size limit, or its queue full)"
        ),
    ] = 0
    rejected_messages: Annotated[
        Count,
        _doc(
            "malformed messages it refused since it started (an actor's weights and actions, the "
            "inference service's weights and observations)"
        ),
    ] = 0
    held: Annotated[
        bool, _doc("actors: the learner's pace message says hold right now (false when missing)")
    ] = False


# --------------------------------------------------------------------------------------------- summary


class ModeFigures(msgspec.Struct, frozen=True):
    """The rolling window of one mode (train or eval) in the summary."""

    episodes: Annotated[
        Count,
        _doc("finished (not aborted) episodes seen in the run, those restored from episodes.csv included"),
    ]
    aborted: Annotated[Count, _doc("aborted episodes")]
    window_episodes: Annotated[Count, _doc("episodes in the window now")]
    window_full: Annotated[bool, _doc("it holds `window` episodes")]
    success_rate: Annotated[Finite | None, _doc("share of successes in the window (null while empty)")]
    mean_steps: Annotated[Finite | None, _doc("over the window")]
    mean_tics: Annotated[Finite | None, _doc("over the window")]
    mean_score: Annotated[Finite | None, _doc("over the window")]
    std_score: Annotated[Finite | None, _doc("over the window (sample std, ddof 1; null below 2 episodes)")]
    min_policy_version: Annotated[Count | None, _doc("the oldest version that played the window")]
    max_policy_version: Annotated[Count | None, _doc("the newest version that played the window")]
    mean_kills: Annotated[Finite | None, _doc("over the window")] = None
    mean_health: Annotated[Finite | None, _doc("over the window: the player's health at the end")] = None


class LearnerFigures(msgspec.Struct, frozen=True, kw_only=True):
    """The learner's last stats in the summary: every figure null before the first stats."""

    alive: Annotated[bool, _doc("a learner's token is present and its heartbeats are fresh")]
    updates: Annotated[Count | None, _doc("`stats.updates`")]
    updates_per_s: Annotated[Finite | None, _doc("`stats.updates_per_s`")]
    samples_per_s: Annotated[Finite | None, _doc("`stats.samples_per_s`")]
    env_steps: Annotated[Count | None, _doc("`stats.env_steps`")]
    policy_version: Annotated[Count | None, _doc("`stats.policy_version`")]
    loss: Annotated[Finite | None, _doc("`stats.loss`")]
    mean_q: Annotated[Finite | None, _doc("`stats.mean_q`")]
    replay_size: Annotated[Count | None, _doc("`stats.replay_size`")]
    rejected_messages: Annotated[Count | None, _doc("`stats.rejected_messages`")]
    dropped_messages: Annotated[Count | None, _doc("`stats.dropped_messages`")]
    stale_sequences: Annotated[Count | None, _doc("`stats.stale_sequences`")]
    device: Annotated[str | None, _doc("`stats.device`")]
    replay_ratio: Annotated[Finite | None, _doc("`stats.replay_ratio`: achieved, last 30 s")] = None
    replay_ratio_target: Annotated[Finite | None, _doc("`stats.replay_ratio_target`")] = None
    actors_held: Annotated[bool | None, _doc("`stats.actors_held`")] = None
    held_share: Annotated[Share | None, _doc("`stats.held_share`")] = None
    holds: Annotated[Count | None, _doc("`stats.holds`")] = None
    nonfinite_sequences: Annotated[Count | None, _doc("`stats.nonfinite_sequences`")] = None
    skipped_updates: Annotated[Count | None, _doc("`stats.skipped_updates`")] = None
    reject_reasons: Annotated[dict[str, Count] | None, _doc("`stats.reject_reasons`")] = None
    last_seen: Annotated[Finite | None, _doc("unix s: when the monitor got the last stats")]
    dropped_oversize: Annotated[Count | None, _doc("`stats.dropped_oversize`")] = None


class ActorFigures(msgspec.Struct, frozen=True):
    """One actor in the summary, from its token, its heartbeats and its episodes."""

    alive: Annotated[bool, _doc("its token is present and its heartbeats are fresh")]
    state: Annotated[
        Literal["alive", "hung", "gone"], _doc("`hung`: token present, heartbeats stale; `gone`: no token")
    ]
    episodes: Annotated[Count, _doc("episodes the monitor got from it")]
    env_steps: Annotated[Count, _doc("environment steps from its heartbeats (over its restarts)")]
    steps_per_s: Annotated[Finite, _doc("its rate (0 unless alive)")]
    policy_version: Annotated[Count | None, _doc("from its last heartbeat or episode")]
    last_seen: Annotated[Finite | None, _doc("unix s: its last token change, heartbeat or episode")]
    buffered_sequences: Annotated[Count, _doc("`heartbeat.buffered`")]
    dropped_sequences: Annotated[Count, _doc("`heartbeat.dropped`")]
    rejected_messages: Annotated[Count, _doc("`heartbeat.rejected_messages`")]
    held: Annotated[bool, _doc("`heartbeat.held`, while alive")] = False


class MonitorFigures(msgspec.Struct, frozen=True):
    """The monitor's own counts in the summary."""

    rejected_messages: Annotated[Count, _doc("malformed messages the monitor refused")]
    dropped_messages: Annotated[
        Count, _doc("messages the monitor dropped unread: over their kind's size limit, or its inbox full")
    ]
    reject_reasons: Annotated[
        dict[str, Count],
        _doc(
            "kind → count of its refusals (`episode steps`, `episode tics`, `episode score`: out of the "
            "scenario's limits, common/wire/admission.py)"
        ),
    ]
    restored_episodes: Annotated[Count, _doc("episodes restored from episodes.csv at its start")]
    drop_reasons: Annotated[dict[str, Count], _doc("`oversize` or `queue full` → count of its drops")] = (
        msgspec.field(default_factory=dict)
    )


class Summary(Message, frozen=True):
    """The monitor's summary: the contract other tools read (built by
    ``common.metrics.run_metrics.RunMetrics``)."""

    kind: ClassVar[str] = "summary"
    added: ClassVar[frozenset[str]] = frozenset({"scenario"})

    run: Annotated[Name, _doc("run name")]
    time: Annotated[Finite, _doc("unix s: when it was built")]
    uptime_s: Annotated[Finite, _doc("seconds since this monitor started")]
    window: Annotated[Count, _doc("episodes per rolling window (`monitor.window`, 100)")]
    train: Annotated[ModeFigures, _doc("the train window, below")]
    eval: Annotated[ModeFigures, _doc("the eval window, below")]
    env_steps: Annotated[
        Count, _doc("environment steps of the run (heartbeats count steps of unfinished episodes too)")
    ]
    env_steps_per_s: Annotated[
        Finite | None,
        _doc("sum of the alive actors' rates, or the counter's rate over 10 s (null if that overflowed)"),
    ]
    learner: Annotated[LearnerFigures, _doc("the learner's last stats, below")]
    actors_alive: Annotated[Count, _doc("actors with their token present and heartbeats fresh")]
    alive: Annotated[dict[str, Count], _doc("role → the same count for every role")]
    actors: Annotated[dict[str, ActorFigures], _doc("actor id → its figures, below")]
    policy_lag: Annotated[Finite | None, _doc("the learner's figure")]
    rejected_messages: Annotated[
        Count, _doc("malformed messages refused by every process: the sum of `rejected_by_role`")
    ]
    rejected_by_role: Annotated[
        dict[str, Count],
        _doc(
            "role → count: the monitor's and the learner's own counts, and every other role's "
            "(actors, infer) summed from their heartbeats"
        ),
    ]
    dropped_messages: Annotated[Count, _doc("dropped by the monitor plus by the learner")]
    monitor: Annotated[MonitorFigures, _doc("the monitor's own counts, below")]
    scenario: Annotated[Name, _doc("the scenario of the run (`env.scenario`)")] = "basic"


JSON_MESSAGES: tuple[type[Message], ...] = (EpisodeRecord, LearnerStats, Pace, Heartbeat, Summary)


# --------------------------------------------------------------------------------------------- binary
# The msgpack messages, declared as data: every field's name, type, bounds and meaning, and every
# array's dtype and shape in terms of the run's geometry. The codec reads and writes the fields in this
# order and checks them with these bounds, Sequence.validate checks the arrays with these dtypes and
# shapes, and docs/keys.md's tables are rendered from here (common.wire.docs).

# The symbols a shape or a bound may name: a dimension or a limit that the receiver's config fixes.
DIMS: dict[str, str] = {
    "T": "`replay.seq_len`",
    "H": "`env.frame_size`",
    "W": "`env.frame_size` (frames are square)",
    "S": "the model's recurrent state size",
    "A": "the scenario's number of actions (basic: 3)",
    "Q": "the number of Q-values the message carries",
}
_TERM = re.compile(r"([A-Z])([+-]\d+)?|(\d+)")

# What a field may be; the codec has one reader per type.
ScalarType = Literal["name", "int", "float", "bool", "mode", "str", "hex", "floats", "sequences", "arrays"]


def dim(term: str | int, sizes: Mapping[str, int]) -> int:
    """A shape's or a bound's term (``3``, ``"T"``, ``"T+1"``, ``"A-1"``) for the receiver's ``sizes``."""
    if isinstance(term, int):
        return term
    symbol, offset = _parse(term)
    return offset if symbol is None else sizes[symbol] + offset


@functools.cache
def _parse(term: str) -> tuple[str | None, int]:
    m = _TERM.fullmatch(term)
    if m is None:
        raise ValueError(f"bad dimension term {term!r}")
    if m.group(3) is not None:
        return None, int(m.group(3))
    return m.group(1), int(m.group(2) or 0)


@dataclass(frozen=True, slots=True)
class Array:
    """A numpy array field: its dtype and its shape in terms of :data:`DIMS`."""

    name: str
    dtype: str
    shape: tuple[str | int, ...]
    doc: str

    def shape_for(self, sizes: Mapping[str, int]) -> tuple[int, ...]:
        return tuple(dim(d, sizes) for d in self.shape)


@dataclass(frozen=True, slots=True)
class Scalar:
    """A plain field: its type, inclusive bounds (terms of :data:`DIMS` allowed) or longest length, and
    ``default`` for a field added within the schema version (a message may leave it out)."""

    name: str
    type: ScalarType
    doc: str
    lo: int | str | None = None
    hi: int | str | None = None
    default: Any = msgspec.NODEFAULT
    items: Binary | None = None  # the map each element of a list of maps is

    @property
    def added(self) -> bool:
        return self.default is not msgspec.NODEFAULT


@dataclass(frozen=True)
class Binary:
    """A msgpack message (or, with an empty ``kind``, a map inside one): its fields in wire order."""

    kind: str
    title: str
    fields: tuple[Scalar | Array, ...]

    @functools.cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @functools.cached_property
    def added(self) -> frozenset[str]:
        """The fields added within the schema version: a message may leave them out."""
        return frozenset(f.name for f in self.fields if isinstance(f, Scalar) and f.added)

    @functools.cached_property
    def arrays(self) -> tuple[Array, ...]:
        return tuple(f for f in self.fields if isinstance(f, Array))

    @functools.cached_property
    def _by_name(self) -> dict[str, Scalar | Array]:
        return {f.name: f for f in self.fields}

    def array(self, name: str) -> Array:
        found = self._by_name[name]
        if not isinstance(found, Array):
            raise TypeError(f"{self.kind}.{name} is not an array")
        return found

    def scalar(self, name: str) -> Scalar:
        found = self._by_name[name]
        if not isinstance(found, Scalar):
            raise TypeError(f"{self.kind}.{name} is not a scalar")
        return found


MAX_SEQUENCES_PER_MESSAGE = 256
MAX_PREVIEW_ACTIONS = 16
MAX_ACTORS = 4096
MAX_ENVS = 1024

SEQUENCE = Binary(
    "",
    "a `common.sequences.Sequence`",
    (
        Array("obs", "uint8", ("T+1", "H", "W"), "preprocessed frames"),
        Array("actions", "uint8", ("T",), "action indices (each below A)"),
        Array("rewards", "float32", ("T",), "rewards as trained (after `env.reward_scale`), finite"),
        Array("terminated", "bool", ("T",), "the episode ended at this step (no bootstrap past it)"),
        Array("truncated", "bool", ("T",), "the time limit ended it at this step (bootstrap)"),
        Array("mask", "bool", ("T",), "real steps: a prefix of true, then padding"),
        Array("state", "float32", ("S",), "the acting network's recurrent state before `obs[0]`, finite"),
        Scalar("first", "bool", "the sequence starts at an episode start"),
        Scalar("policy_version", "int", "the oldest weights version that acted in it", lo=0),
    ),
)

EXPERIENCE = Binary(
    "experience",
    "one actor's batch of finished sequences",
    (
        Scalar("actor", "name", "the sending actor (equals `<actor>` in the key)"),
        Scalar("time", "float", "unix s: when it was sent"),
        Scalar(
            "scenario",
            "str",
            "`env.scenario` of the games played; a learner running another scenario refuses the message "
            "(counted as a rejected message, never stored)",
            hi=64,
            default="basic",
        ),
        Scalar(
            "sequences",
            "sequences",
            "the sequences, below",
            lo=1,
            hi=MAX_SEQUENCES_PER_MESSAGE,
            items=SEQUENCE,
        ),
    ),
)

WEIGHTS = Binary(
    "weights",
    "versioned weights with their digest",
    (
        Scalar(
            "version",
            "int",
            "policy version, rising within an epoch (a resumed learner continues above the last one it "
            "published: `published_version.json`)",
            lo=0,
        ),
        Scalar("model", "str", "`model.name`; an actor running another model refuses it", hi=64),
        Scalar(
            "scenario",
            "str",
            "`env.scenario` the weights were trained on; an actor or `infer` running another scenario "
            "refuses it (counted as a rejected message, never loaded)",
            hi=64,
            default="basic",
        ),
        Scalar(
            "epoch",
            "hex",
            "the learner start that published it: 32 random hex digits drawn at each start",
            hi=64,
            default="",
        ),
        Scalar(
            "digest",
            "str",
            "hex sha256 over, for each tensor in sorted name order, "
            "`name\\0dtype\\0shape\\0nbytes\\0` + bytes",
            hi=64,
        ),
        Scalar("time", "float", "unix s: when it was sent"),
        Scalar(
            "tensors",
            "arrays",
            "the state dict (BatchNorm statistics included); names, shapes and dtypes are the local model's",
            lo=1,
            hi=4096,
        ),
    ),
)

PREVIEW = Binary(
    "preview",
    "one frame an actor's environment saw, for the dashboard",
    (
        Scalar("actor", "name", "the actor (equals `<actor>` in the key, else refused)"),
        Scalar("env", "int", "which of its environments", lo=0, hi=MAX_ENVS),
        Scalar("mode", "mode", "the episode's mode (an evaluation environment is preferred)"),
        Scalar("action", "int", "the action taken on that frame (below `len(q)`)", lo=0, hi="Q-1"),
        Scalar(
            "q",
            "floats",
            "the Q-value of every action (null where not finite)",
            lo=1,
            hi=MAX_PREVIEW_ACTIONS,
        ),
        Scalar("policy_version", "int", "weights version that acted", lo=0),
        Scalar("time", "float", "unix s: when it was sent"),
        Array(
            "frame", "uint8", ("H", "W"), "the preprocessed frame the network saw (checked by the monitor)"
        ),
    ),
)

OBS = Binary(
    "obs",
    "one observation of a thin actor (remote inference)",
    (
        Scalar("actor", "name", "the actor (equals `<actor>` in the key, else refused)"),
        Scalar(
            "index", "int", "its index among `num_actors` (its exploration temperature)", lo=0, hi=MAX_ACTORS
        ),
        Scalar("num_actors", "int", "actors of the run (above `index`)", lo=1, hi=MAX_ACTORS),
        Scalar("step", "int", "the actor's step counter: the reply is matched on it", lo=0),
        Array("obs", "uint8", ("H", "W"), "the preprocessed frame to act on"),
        Scalar(
            "reset", "bool", "`obs` is the first frame of an episode (nothing to record for the last action)"
        ),
        Scalar("reward", "float", "what the previous action earned (ignored on a reset)"),
        Scalar("terminated", "bool", "the previous action ended the episode (`obs` is its last frame)"),
        Scalar("truncated", "bool", "the time limit ended it (ignored when `terminated`)"),
        Scalar("mode", "mode", "exploring, or greedy evaluation"),
    ),
)

ACTION = Binary(
    "action",
    "the inference service's answer to one observation",
    (
        Scalar("actor", "name", "the actor it answers"),
        Scalar("step", "int", "the observation's `step`", lo=0),
        Scalar("action", "int", "the action to take", lo=0, hi="A-1"),
        Scalar("policy_version", "int", "the weights version that chose it", lo=0),
        Scalar("temperature", "float", "the Boltzmann temperature it was drawn at (0: greedy)"),
    ),
)

BINARY_MESSAGES: tuple[Binary, ...] = (EXPERIENCE, WEIGHTS, PREVIEW, OBS, ACTION)


# --------------------------------------------------------------------------------------------- wire


def annotations_of(tp: Any) -> tuple[Any, list[msgspec.Meta]]:
    """(the bare type, every Meta on it), through nested Annotated."""
    metas: list[msgspec.Meta] = []
    while get_origin(tp) is Annotated:
        tp, *extra = get_args(tp)
        metas += [m for m in extra if isinstance(m, msgspec.Meta)]
    return tp, metas


_WIRE_TYPES: dict[type, type] = {}


def wire_type(cls: type[Message]) -> type:
    """The decoding twin of ``cls``: ``v`` and ``kind`` first, then every field, required on the wire
    unless it is in ``cls.added`` (a default for a producer is not a default for a sender)."""
    if cls not in _WIRE_TYPES:
        hints = get_type_hints(cls, include_extras=True)
        specs: list[Any] = [("v", int), ("kind", str)]
        for f in msgspec.structs.fields(cls):
            if f.name in cls.added and f.default is msgspec.NODEFAULT:  # a mutable default (a dict)
                specs.append((f.name, hints[f.name], msgspec.field(default_factory=f.default_factory)))
            elif f.name in cls.added:
                specs.append((f.name, hints[f.name], f.default))
            else:
                specs.append((f.name, hints[f.name]))
        _WIRE_TYPES[cls] = msgspec.defstruct(f"{cls.__name__}Wire", specs, kw_only=True, frozen=True)
    return _WIRE_TYPES[cls]


def field_names(cls: type[msgspec.Struct]) -> tuple[str, ...]:
    return cls.__struct_fields__


def field_types(cls: type[msgspec.Struct]) -> dict[str, type]:
    """name -> the plain Python type of each field (``bool``, ``int``, ``float``, ``str``; a Literal of
    strings is ``str``; an optional one is its non-null type), e.g. to parse a CSV row."""
    out: dict[str, type] = {}
    for name, tp in get_type_hints(cls, include_extras=True).items():
        if name not in cls.__struct_fields__:
            continue
        bare, _ = annotations_of(tp)
        if get_origin(bare) in (Union, types.UnionType):
            bare, _ = annotations_of(next(a for a in get_args(bare) if a is not type(None)))
        if get_origin(bare) is Literal:
            bare = type(get_args(bare)[0])
        out[name] = bare if isinstance(bare, type) else object
    return out


def path_type(cls: type[msgspec.Struct], path: str) -> type:
    """The plain type at a dotted path of ``cls`` (``"eval.mean_score"`` of Summary: float); KeyError
    if the model has no such field."""
    head, _, rest = path.partition(".")
    if head not in cls.__struct_fields__:
        raise KeyError(f"{cls.__name__} has no field {head!r} (in {path!r})")
    tp = field_types(cls)[head]
    if not rest:
        return tp
    if not (isinstance(tp, type) and issubclass(tp, msgspec.Struct)):
        raise KeyError(f"{cls.__name__}.{head} is not a map of named fields (in {path!r})")
    return path_type(tp, rest)
