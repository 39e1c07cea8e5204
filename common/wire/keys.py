"""The Zenoh key space: the one module that spells a key (docs/keys.md describes each one).

Every key lives under ``ncpdoom/<run>``, split like the paper's nodes: ``state/`` (what the actors
produce), ``ai/`` (what the learner produces), ``visualization/`` (what the monitor produces), plus
``alive/`` (liveliness tokens) and ``heartbeat/`` (application heartbeats: a hung process keeps its
liveliness token, but stops beating). Pure strings; nothing here imports zenoh.
"""

from __future__ import annotations

import re

PREFIX = "ncpdoom"

ROLE_ACTOR = "actor"
ROLE_LEARNER = "learner"
ROLE_MONITOR = "monitor"
ROLE_ROUTER = "router"

# One key chunk: no '/', no wildcards ('*', '$'), no '#'/'?' (selectors, URLs), no spaces, no leading '@'.
NAME_PATTERN = r"^[A-Za-z0-9_.\-]{1,128}\Z"  # \Z, not $: "$" also matches before a final newline
_NAME = re.compile(NAME_PATTERN)


def check_name(what: str, name: str) -> str:
    """Return ``name`` if it can be one key chunk, else raise ValueError naming ``what``."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"{what} name {name!r} cannot be part of a Zenoh key: use 1-128 characters from "
            "A-Z a-z 0-9 _ . - (no '/', '*', '$', '#', '?' or spaces)"
        )
    return name


def run_prefix(run: str) -> str:
    return f"{PREFIX}/{check_name('run', run)}"


def experience(run: str, actor: str) -> str:
    """Actor -> learner: msgpack batches of sequences."""
    return f"{run_prefix(run)}/state/{check_name('actor', actor)}/experience"


def experience_all(run: str) -> str:
    return f"{run_prefix(run)}/state/*/experience"


def episode(run: str, actor: str) -> str:
    """Actor -> monitor: one finished episode (JSON)."""
    return f"{run_prefix(run)}/state/{check_name('actor', actor)}/episode"


def episode_all(run: str) -> str:
    return f"{run_prefix(run)}/state/*/episode"


def preview(run: str, actor: str) -> str:
    """Actor -> monitor: a low-rate preview (one frame, its action and Q-values; msgpack); off by default."""
    return f"{run_prefix(run)}/state/{check_name('actor', actor)}/preview"


def preview_all(run: str) -> str:
    return f"{run_prefix(run)}/state/*/preview"


def weights(run: str) -> str:
    """Learner -> actors: versioned weights (msgpack); also a queryable answering the latest ones."""
    return f"{run_prefix(run)}/ai/weights"


def stats(run: str) -> str:
    """Learner -> monitor: training figures (JSON)."""
    return f"{run_prefix(run)}/ai/stats"


def pace(run: str) -> str:
    """Learner -> actors: hold or run (JSON), the replay-ratio limiter's word (common/learning/pacing.py)."""
    return f"{run_prefix(run)}/ai/pace"


def summary(run: str) -> str:
    """Monitor -> anyone: the run summary (JSON), published and answered as a query."""
    return f"{run_prefix(run)}/visualization/summary"


def alive(run: str, role: str, id: str) -> str:
    """The liveliness token of one process."""
    return f"{run_prefix(run)}/alive/{check_name('role', role)}/{check_name('id', id)}"


def alive_all(run: str) -> str:
    return f"{run_prefix(run)}/alive/*/*"


def alive_role(run: str, role: str) -> str:
    """The liveliness tokens of every process of one role, e.g. the learner's (actors watch it)."""
    return f"{run_prefix(run)}/alive/{check_name('role', role)}/*"


def obs(run: str, actor: str) -> str:
    """Remote-inference mode: one actor's per-step observation (msgpack; a query or a put)."""
    return f"{run_prefix(run)}/state/{check_name('actor', actor)}/obs"


def obs_all(run: str) -> str:
    return f"{run_prefix(run)}/state/*/obs"


def action(run: str, actor: str) -> str:
    """Remote-inference mode: the inference service's answer to one actor (msgpack)."""
    return f"{run_prefix(run)}/ai/{check_name('actor', actor)}/action"


def actor_of_obs(key: str) -> str:
    """The actor named by an obs key; ValueError for any other key."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != PREFIX or parts[2] != "state" or parts[4] != "obs":
        raise ValueError(f"{key!r} is not an obs key ({PREFIX}/<run>/state/<actor>/obs)")
    check_name("run", parts[1])
    return check_name("actor", parts[3])


def alive_every_run() -> str:
    """Liveliness tokens of every run (what a router may log)."""
    return f"{PREFIX}/*/alive/*/*"


def heartbeat(run: str, role: str, id: str) -> str:
    """The application heartbeat of one process (JSON)."""
    return f"{run_prefix(run)}/heartbeat/{check_name('role', role)}/{check_name('id', id)}"


def heartbeat_all(run: str) -> str:
    return f"{run_prefix(run)}/heartbeat/*/*"


def _chunks(key: str, middle: str, what: str) -> list[str]:
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != PREFIX or parts[2] != middle:
        raise ValueError(f"{key!r} is not a {what} key ({PREFIX}/<run>/{middle}/<role>/<id>)")
    for name, value in (("run", parts[1]), ("role", parts[3]), ("id", parts[4])):
        check_name(name, value)
    return parts


def parse_alive(key: str) -> tuple[str, str]:
    """``ncpdoom/<run>/alive/<role>/<id>`` -> ``(role, id)``; ValueError for any other key."""
    parts = _chunks(key, "alive", "liveliness")
    return parts[3], parts[4]


def parse_heartbeat(key: str) -> tuple[str, str]:
    """``ncpdoom/<run>/heartbeat/<role>/<id>`` -> ``(role, id)``; ValueError for any other key."""
    parts = _chunks(key, "heartbeat", "heartbeat")
    return parts[3], parts[4]


def actor_of(key: str) -> str:
    """The actor named by an experience, episode or preview key; ValueError for any other key."""
    parts = str(key).split("/")
    if (
        len(parts) != 5
        or parts[0] != PREFIX
        or parts[2] != "state"
        or parts[4] not in ("experience", "episode", "preview")
    ):
        raise ValueError(
            f"{key!r} is not an experience, episode or preview key ({PREFIX}/<run>/state/<actor>/...)"
        )
    check_name("run", parts[1])
    return check_name("actor", parts[3])
