"""The key space: every key spelled once, names validated, parsers round-trip."""

from __future__ import annotations

import pytest

from common.wire import keys


def test_keys_follow_the_table() -> None:
    assert keys.experience("r1", "a0") == "ncpdoom/r1/state/a0/experience"
    assert keys.experience_all("r1") == "ncpdoom/r1/state/*/experience"
    assert keys.episode("r1", "a0") == "ncpdoom/r1/state/a0/episode"
    assert keys.episode_all("r1") == "ncpdoom/r1/state/*/episode"
    assert keys.preview("r1", "a0") == "ncpdoom/r1/state/a0/preview"
    assert keys.preview_all("r1") == "ncpdoom/r1/state/*/preview"
    assert keys.weights("r1") == "ncpdoom/r1/ai/weights"
    assert keys.stats("r1") == "ncpdoom/r1/ai/stats"
    assert keys.summary("r1") == "ncpdoom/r1/visualization/summary"
    assert keys.alive("r1", "actor", "a0") == "ncpdoom/r1/alive/actor/a0"
    assert keys.alive_all("r1") == "ncpdoom/r1/alive/*/*"
    assert keys.heartbeat("r1", "learner", "l0") == "ncpdoom/r1/heartbeat/learner/l0"
    assert keys.heartbeat_all("r1") == "ncpdoom/r1/heartbeat/*/*"


@pytest.mark.parametrize(
    "bad", ["", "a/b", "a*", "**", "$*", "a#b", "a?b", "a b", "tab\t", "@admin", "é", "x" * 129]
)
def test_bad_names_are_refused_with_a_clear_message(bad: str) -> None:
    with pytest.raises(ValueError, match="cannot be part of a Zenoh key"):
        keys.experience("run", bad)
    with pytest.raises(ValueError, match="run name"):
        keys.summary(bad)


def test_non_string_names_are_refused() -> None:
    with pytest.raises(ValueError):
        keys.alive("r", "actor", 3)  # type: ignore[arg-type]


def test_parsers_round_trip() -> None:
    assert keys.parse_alive(keys.alive("r", "actor", "host-1.2")) == ("actor", "host-1.2")
    assert keys.parse_heartbeat(keys.heartbeat("r", "learner", "l")) == ("learner", "l")
    assert keys.actor_of(keys.experience("r", "a7")) == "a7"
    assert keys.actor_of(keys.episode("r", "a7")) == "a7"
    assert keys.actor_of(keys.preview("r", "a7")) == "a7"


@pytest.mark.parametrize(
    "key",
    [
        "ncpdoom/r/alive/actor",
        "ncpdoom/r/alive/actor/a/extra",
        "other/r/alive/actor/a",
        "ncpdoom/r/heartbeat/actor/a",
        "ncpdoom/r/alive/act*/a",
    ],
)
def test_parse_alive_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse_alive(key)


@pytest.mark.parametrize(
    "key", ["ncpdoom/r/state/a/weights", "ncpdoom/r/ai/weights", "ncpdoom/r/state/*/episode"]
)
def test_actor_of_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.actor_of(key)
