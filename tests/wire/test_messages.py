"""The JSON messages declared once (common/wire/schema.py): docs/keys.md is generated from them, and the
models' checks are the ones the wire enforces."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from common.metrics import run_metrics
from common.wire import codec, docs, keys, schema
from common.wire.schema import EpisodeRecord, Heartbeat, LearnerStats, Pace, Summary

KEYS_MD = Path(__file__).resolve().parents[2] / "docs" / "keys.md"


def test_keys_md_tables_are_generated_from_the_models() -> None:
    text = KEYS_MD.read_text()
    assert docs.render_keys_md(text) == text, "docs/keys.md drifted: run `python -m common.wire.docs --write`"
    for cls in schema.JSON_MESSAGES:
        for name in cls.__struct_fields__:
            assert f"| `{name}` |" in text, f"{cls.kind}.{name} is not in docs/keys.md"


def test_a_drifted_table_is_caught() -> None:
    text = KEYS_MD.read_text().replace("| `tics` | int ≥ 0 |", "| `tics` | int |")
    assert docs.render_keys_md(text) != text
    with pytest.raises(KeyError, match="no markers"):
        docs.render_keys_md(text.replace("<!-- messages:pace -->", ""))


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a b", "a\n", "\na", "é", "x" * 129, "tab\t"])
def test_the_name_type_is_check_name(bad: str) -> None:
    with pytest.raises(ValueError, match="cannot be part"):
        keys.check_name("actor", bad)
    with pytest.raises(ValueError, match="regex"):
        codec.encode_heartbeat(Heartbeat("actor", bad))
    body = {**json.loads(codec.encode_heartbeat(Heartbeat("actor", "a0"))), "id": bad}
    with pytest.raises(codec.WireError, match="regex"):
        codec.decode_heartbeat(json.dumps(body).encode())


@pytest.mark.parametrize(
    "message",
    [
        EpisodeRecord("a0", 1, True, 10, 40, 71.0, 3, "eval", 0.5, False, 0.0, 5.0),
        EpisodeRecord(
            "a0", 2, False, 50, 200, 3.0, 3, "eval", kills=4, health=-6.0, scenario="defend_the_line"
        ),
        LearnerStats(updates=3, loss=0.5, device="cuda:0 (NVIDIA H100)", held_share=1.0, holds=2),
        Pace(hold=True, learning=True, excess_steps=-3.5, replay_ratio=None, target=0.25),
        Heartbeat("infer", "i-0", env_steps=7, rejected_messages=2, held=True),
    ],
)
def test_every_message_round_trips_and_says_its_kind(message: schema.Message) -> None:
    codecs: dict[type, tuple[Callable[[Any], bytes], Callable[[bytes], Any]]] = {
        EpisodeRecord: (codec.encode_episode, codec.decode_episode),
        LearnerStats: (codec.encode_stats, codec.decode_stats),
        Pace: (codec.encode_pace, codec.decode_pace),
        Heartbeat: (codec.encode_heartbeat, codec.decode_heartbeat),
    }
    encode, decode = codecs[type(message)]
    payload = encode(message)
    body = json.loads(payload)
    assert body["v"] == schema.SCHEMA_VERSION and body["kind"] == type(message).kind
    assert list(body)[2:] == list(type(message).__struct_fields__)  # the fields, in their order
    assert decode(payload) == message


@pytest.mark.parametrize(
    "message, field, value",
    [
        (Pace(hold=True), "target", 0.0),
        (LearnerStats(), "held_share", 1.5),
        (LearnerStats(), "device", "x" * 129),
        (LearnerStats(), "updates", -1),
        (EpisodeRecord("a", 0, True, 1, 1, 0.0, 0, "train"), "mode", "test"),
        (EpisodeRecord("a", 0, True, 1, 1, 0.0, 0, "train"), "score", float("inf")),
        (EpisodeRecord("a", 0, True, 1, 1, 0.0, 0, "train"), "success", 1),
    ],
)
def test_the_model_checks_both_ends(message: schema.Message, field: str, value: object) -> None:
    """A producer's bug raises ValueError at the producer; the same value from the wire is WireError."""
    bad = type(message)(**{**{n: getattr(message, n) for n in message.__struct_fields__}, field: value})
    with pytest.raises(ValueError, match=field):
        codec._encode_message(bad)
    body = json.loads(codec._encode_message(message))
    body[field] = value
    text = json.dumps(body).replace("Infinity", "1e999")  # JSON has no infinity: an overflowing number
    with pytest.raises(codec.WireError, match=field):
        codec._decode_message(text.encode(), type(message))


def test_only_the_fields_added_within_the_version_may_be_missing() -> None:
    body = json.loads(codec.encode_stats(LearnerStats(updates=4, holds=3, actors_held=True)))
    for name in LearnerStats.added:
        del body[name]
    got = codec.decode_stats(json.dumps(body).encode())
    assert got.updates == 4 and got.holds == 0 and not got.actors_held  # the defaults
    for name in set(LearnerStats.__struct_fields__) - LearnerStats.added:  # a default is not optional
        partial = {k: v for k, v in body.items() if k != name}
        with pytest.raises(codec.WireError, match=f"missing required field `{name}`"):
            codec.decode_stats(json.dumps(partial).encode())


def test_the_summary_model_reads_what_the_monitor_builds() -> None:
    m = run_metrics.RunMetrics("r", window=2, start_time=0.0)
    m.set_alive("actor", "a0", True, now=1.0)
    m.add_heartbeat(Heartbeat("actor", "a0", env_steps=50, steps_per_s=10.0, buffered=2, held=True), now=1.0)
    m.add_episode(EpisodeRecord("a0", 0, True, 20, 80, 71.0, 3, "eval", time=1.0), now=1.5)
    m.add_stats(LearnerStats(updates=9, loss=float("nan")), now=1.5)
    built = m.build_summary(2.0, rejected_messages=1, reject_reasons={"episode": 1})
    payload = codec.encode_summary(built)
    model = codec.decode_summary_model(payload)
    assert isinstance(model, Summary)
    assert model.eval.mean_score == 71.0 and model.learner.updates == 9 and model.learner.loss is None
    assert model.actors["a0"].buffered_sequences == 2 and model.actors["a0"].held
    assert model.monitor.reject_reasons == {"episode": 1}
    assert list(built) == list(Summary.__struct_fields__)  # the dict has the model's fields, in order
    assert codec.decode_summary(payload) == {
        k: v for k, v in json.loads(payload).items() if k not in ("v", "kind")
    }
    with pytest.raises(codec.WireError, match="actors_alive"):
        codec.summary_model({k: v for k, v in built.items() if k != "actors_alive"})


def test_field_types_are_the_plain_types() -> None:
    assert schema.field_types(EpisodeRecord)["mode"] is str
    assert schema.field_types(LearnerStats)["loss"] is float
    assert schema.field_types(Heartbeat)["held"] is bool
    assert EpisodeRecord.__struct_fields__ == run_metrics.CSV_COLUMNS


def test_the_dashboard_charts_numbers_of_the_summary_model() -> None:
    from services.monitor.dashboard import HISTORY_FIELDS

    assert all(schema.path_type(Summary, f) in (int, float, bool) for f in HISTORY_FIELDS)
    assert schema.path_type(Summary, "eval.mean_score") is float
    for bad in ("eval.no_such", "nothing", "run.x"):
        with pytest.raises(KeyError):
            schema.path_type(Summary, bad)


def test_deep_nesting_in_an_unknown_field_is_a_wire_error() -> None:
    body = codec.encode_heartbeat(Heartbeat("actor", "a0"))[:-1]
    for deep in (b"[" * 200_000 + b"]" * 200_000, b'{"a":' * 100_000 + b"1" + b"}" * 100_000):
        with pytest.raises(codec.WireError, match="heartbeat"):
            codec.decode_heartbeat(body + b',"future":' + deep + b"}")


def test_the_bytes_on_the_wire_are_the_ones_other_clients_always_read() -> None:
    """json.dumps's text of the model's values (an int given for a float travels as a float)."""
    pace = Pace(hold=True, excess_steps=5, target=2, time=3)
    assert codec.encode_pace(pace) == (
        b'{"v":1,"kind":"pace","hold":true,"learning":false,"excess_steps":5.0,"replay_ratio":null,'
        b'"target":2.0,"time":3.0}'
    )
    beat = Heartbeat("actor", "a", 1.5, 3, 2.25, 1, 4, 0, 0, 0, True)
    assert codec.encode_heartbeat(beat) == (
        b'{"v":1,"kind":"heartbeat","role":"actor","id":"a","time":1.5,"env_steps":3,"steps_per_s":2.25,'
        b'"episodes":1,"policy_version":4,"buffered":0,"dropped":0,"rejected_messages":0,"held":true}'
    )


def test_a_summary_whose_rate_overflowed_still_reads() -> None:
    """Two hostile heartbeats' rates sum to infinity: the summary says null, and stays a summary."""
    m = run_metrics.RunMetrics("r", start_time=0.0)
    for actor in ("a", "b"):
        m.set_alive("actor", actor, True, now=1.0)
        m.add_heartbeat(Heartbeat("actor", actor, steps_per_s=1e308), now=1.0)
    model = codec.summary_model(m.build_summary(1.5))
    assert model.env_steps_per_s is None and "(-/s)" in run_metrics.format_line(model)


def test_an_older_monitors_summary_reads_without_the_limiter_figures() -> None:
    built = run_metrics.RunMetrics("r", start_time=0.0).build_summary(1.0)
    for name in docs.optional_fields(schema.LearnerFigures):
        del built["learner"][name]
    model = codec.summary_model(built)
    assert model.learner.replay_ratio is None and model.learner.holds is None
    assert "ratio -/-" in run_metrics.format_line(model)
    del built["learner"]["updates"]  # but a figure that was always there is required
    with pytest.raises(codec.WireError, match="updates"):
        codec.summary_model(built)


def test_an_episode_without_kills_health_or_scenario_still_decodes() -> None:
    body = json.loads(codec.encode_episode(EpisodeRecord("a0", 1, True, 10, 40, 71.0, 3, "eval", kills=1)))
    for name in ("kills", "health", "scenario"):
        del body[name]
    old = codec.decode_episode(json.dumps(body).encode())
    assert (old.kills, old.health, old.scenario) == (0, 0.0, "basic")
    body["kills"] = -1
    with pytest.raises(codec.WireError, match="kills"):
        codec.decode_episode(json.dumps(body).encode())
