"""Bad input, property-tested with hypothesis: every decoder on every kind of malformed message raises
WireError and nothing else; replayed and duplicated messages, stale or tampered weights are refused or
ignored by the services' own code; nothing on the wire or in a checkpoint can run code when loaded.

The malformed messages come from tests/badwire.py (also used by the live flood, tests/system/test_flood.py);
hypothesis drives every random choice, so a failure shrinks to a small reproducible case.
"""

from __future__ import annotations

import math
import pickle
import random
import re
import tracemalloc
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from badwire import (
    ALLOWED,
    JUNK_DTYPES,
    KINDS,
    MUTATIONS,
    Geometry,
    Wire,
    applies,
    dump,
    get,
    is_array,
    mutate,
    nodes,
    put,
    required_paths,
)
from badwire import load as load_tree
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from common.config import load_config
from common.wire import admission, codec, keys, schema

REPO = Path(__file__).resolve().parents[2]
W = Wire()
PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = {("weights", "oversized"), ("weights", "long-list")}  # 64 MiB / 4097 tensors per example
PAIRS = [(k, m) for k in KINDS for m in MUTATIONS if applies(m, k, W)]
ARRAY_KINDS = ("experience", "weights", "preview", "obs")


def only_wire_errors(kind: str, payload: object) -> bool:
    """True if refused, False if accepted; any exception other than WireError fails the test."""
    return W.refused(kind, payload)


def valid_tree(kind: str, seed: int) -> Any:
    return load_tree(kind, W.valid(kind, np.random.default_rng(seed)))


# Any value msgpack and JSON can both carry (floats NaN and infinity included: JSON writes them as
# NaN/Infinity, which a receiver must refuse).
LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["actor-0", "eval", "train", "a/b", "*", "", "x" * 5000]),
)
VALUES = st.recursive(
    LEAVES,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


# ------------------------------------------------------------------------------------- decoders


@pytest.mark.parametrize("kind", KINDS)
@PROPS
@given(payload=st.binary(max_size=4096))
def test_random_bytes_raise_wire_errors_only(kind: str, payload: bytes) -> None:
    assert only_wire_errors(kind, payload)  # random bytes are never a valid message


@pytest.mark.parametrize("kind", KINDS)
@FEW
@given(seed=st.integers(0, 2**32 - 1), other=st.sampled_from([None, "text", 12, 1.5, [1], {"v": 1}]))
def test_valid_messages_decode_and_non_bytes_are_refused(kind: str, seed: int, other: object) -> None:
    assert not only_wire_errors(kind, W.valid(kind, np.random.default_rng(seed)))  # the mutations' seeds
    assert only_wire_errors(kind, other)


@pytest.mark.parametrize("kind", KINDS)
@PROPS
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_every_truncation_is_refused(kind: str, seed: int, data: st.DataObject) -> None:
    payload = W.valid(kind, np.random.default_rng(seed))
    cut = data.draw(st.integers(0, len(payload) - 1))
    assert only_wire_errors(kind, payload[:cut])


@pytest.mark.parametrize(("kind", "mutation"), [p for p in PAIRS if p not in SLOW])
@PROPS
@given(rng=st.randoms(use_true_random=False))
def test_every_mutation_of_every_kind_is_refused(kind: str, mutation: str, rng: random.Random) -> None:
    payload = mutate(mutation, kind, W, rng)
    assume(payload is not None)
    assert only_wire_errors(kind, payload), f"{mutation} of a {kind} message was accepted"


@pytest.mark.parametrize(("kind", "mutation"), sorted(SLOW))
def test_huge_weights_messages_are_refused(kind: str, mutation: str) -> None:
    for seed in range(2):
        payload = mutate(mutation, kind, W, random.Random(seed))
        assert payload is not None and only_wire_errors(kind, payload)


@pytest.mark.parametrize("kind", KINDS)
@PROPS
@given(
    seed=st.integers(0, 2**16),
    v=st.one_of(
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(allow_nan=True),
        st.text(max_size=4),
        st.none(),
        st.booleans(),
        st.lists(st.integers(0, 3), max_size=2),
    ),
)
def test_any_other_schema_version_is_refused(kind: str, seed: int, v: object) -> None:
    assume(not (type(v) is int and v == schema.SCHEMA_VERSION))
    tree = valid_tree(kind, seed)
    tree["v"] = v
    assert only_wire_errors(kind, dump(kind, tree))


@pytest.mark.parametrize("kind", KINDS)
@PROPS
@given(seed=st.integers(0, 2**16), data=st.data())
def test_any_value_anywhere_raises_wire_errors_only(kind: str, seed: int, data: st.DataObject) -> None:
    """No crash whatever the value at whatever place (it may be accepted where it is legal)."""
    tree = valid_tree(kind, seed)
    path, _ = data.draw(st.sampled_from(nodes(tree)), label="path")
    put(tree, path, data.draw(VALUES, label="value"))
    only_wire_errors(kind, dump(kind, tree))


@pytest.mark.parametrize("kind", [k for k in KINDS if k != "summary"])
@PROPS
@given(seed=st.integers(0, 2**16), data=st.data())
def test_nan_and_infinity_in_any_number_are_refused(kind: str, seed: int, data: st.DataObject) -> None:
    tree = valid_tree(kind, seed)
    floats = [(p, v) for p, v in nodes(tree) if isinstance(v, float)]
    assume(floats)
    path, _ = data.draw(st.sampled_from(floats))
    put(tree, path, data.draw(st.sampled_from([math.nan, math.inf, -math.inf])))
    assert only_wire_errors(kind, dump(kind, tree))


@PROPS
@given(seed=st.integers(0, 2**16), data=st.data())
def test_nan_anywhere_in_a_summary_is_refused(seed: int, data: st.DataObject) -> None:
    tree = valid_tree("summary", seed)
    path, _ = data.draw(st.sampled_from(nodes(tree)))
    put(tree, path, data.draw(st.sampled_from([math.nan, math.inf, -math.inf])))
    assert only_wire_errors("summary", dump("summary", tree))


def _arrays(tree: Any) -> list[tuple[tuple[Any, ...], Any]]:
    return [(p, v) for p, v in nodes(tree) if is_array(v)]


@pytest.mark.parametrize("kind", ARRAY_KINDS)
@PROPS
@given(
    seed=st.integers(0, 2**16),
    data=st.data(),
    dtype=st.one_of(st.sampled_from([*ALLOWED, *JUNK_DTYPES]), st.text(max_size=10)),
    shape=st.one_of(st.none(), st.lists(st.integers(-(2**40), 2**40), max_size=10)),
)
def test_wrong_dtypes_and_shapes_are_refused(
    kind: str, seed: int, data: st.DataObject, dtype: str, shape: list[int] | None
) -> None:
    tree = valid_tree(kind, seed)
    _, arr = data.draw(st.sampled_from(_arrays(tree)))
    new_shape = arr["shape"] if shape is None else shape
    assume(dtype != arr["dtype"] or new_shape != arr["shape"])
    arr["dtype"], arr["shape"] = dtype, new_shape
    assert only_wire_errors(kind, dump(kind, tree))


@pytest.mark.parametrize("kind", ARRAY_KINDS)
@FEW
@given(
    seed=st.integers(0, 2**16),
    data=st.data(),
    shape=st.lists(st.integers(2**16, 2**31), min_size=1, max_size=8),
)
def test_absurd_declared_sizes_allocate_nothing(
    kind: str, seed: int, data: st.DataObject, shape: list[int]
) -> None:
    tree = valid_tree(kind, seed)
    _, arr = data.draw(st.sampled_from(_arrays(tree)))
    arr["shape"] = shape  # gigabytes to petabytes declared, a few bytes sent
    payload = dump(kind, tree)
    tracemalloc.start()
    try:
        assert only_wire_errors(kind, payload)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * len(payload) + 2**20, f"{peak} bytes allocated for a {len(payload)}-byte message"


@pytest.mark.parametrize("kind", [k for k in KINDS if k != "summary"])
@PROPS
@given(seed=st.integers(0, 2**16), data=st.data())
def test_a_missing_field_anywhere_is_refused(kind: str, seed: int, data: st.DataObject) -> None:
    tree = valid_tree(kind, seed)
    path = data.draw(st.sampled_from(required_paths(kind, tree)))
    del get(tree, path[:-1])[path[-1]]
    assert only_wire_errors(kind, dump(kind, tree))


# ------------------------------------------------------------------------------------- replays


@given(st.lists(st.binary(max_size=8), max_size=60), st.integers(1, 16))
def test_replay_filter_flags_exact_repeats_within_its_window(payloads: list[bytes], size: int) -> None:
    f = admission.ReplayFilter(size)
    window: list[bytes] = []
    for p in payloads:
        assert f.seen(p) == (p in window)
        if p not in window:
            window = [*window, p][-size:]


@pytest.fixture(scope="module")
def model_tensors() -> tuple[Any, dict[str, np.ndarray]]:
    from common.agent.models import build_model, state_dict_to_numpy

    cfg = load_config(environ={})
    model = build_model(cfg.model, cfg.env.frame_size)
    return model, state_dict_to_numpy(model.state_dict())


def test_weights_tampered_older_or_replayed_never_reach_the_model(model_tensors: Any) -> None:
    from common.agent.inference import InferenceCore
    from common.agent.weights_gate import WeightsInbox

    model, tensors = model_tensors
    core = InferenceCore(load_config(environ={}), model=model)  # a real target: model, gate, load_weights
    rejects = admission.RejectCounter()
    inbox = WeightsInbox(core, "ncp", rejects)
    trained = {k: (v + 1 if v.dtype.kind == "f" else v) for k, v in tensors.items()}
    good5 = codec.encode_weights(5, "ncp", trained)
    tree = msgpack.unpackb(codec.encode_weights(10**9, "ncp", trained))
    tree["digest"] = "0" * 64  # a forged far-future version with the wrong digest
    assert not inbox.offer(msgpack.packb(tree)) and inbox.gate.last == -1  # the gate did not move
    nan = dict(trained)
    name = next(k for k, v in trained.items() if v.dtype.kind == "f" and v.size)
    nan[name] = trained[name].copy()
    nan[name].flat[0] = np.nan
    assert not inbox.offer(codec.encode_weights(6, "ncp", nan))  # digest fits, NaN does not
    assert not inbox.offer(codec.encode_weights(7, "lstm", trained))  # another model's
    assert inbox.offer(good5) and core.policy_version == 5
    assert not inbox.offer(good5)  # replayed: not newer
    assert not inbox.offer(codec.encode_weights(3, "ncp", tensors))  # older: ignored
    assert core.policy_version == 5 and rejects.total == 3  # the ignored ones are not malformed
    digest = codec.weights_digest(trained)
    from common.agent.models import state_dict_to_numpy

    assert codec.weights_digest(state_dict_to_numpy(model.state_dict())) == digest  # what v5 carried


@pytest.fixture(scope="module")
def learner(tmp_path_factory: pytest.TempPathFactory) -> Any:
    from common.learning.learner import LearnerCore

    overrides = ["replay.capacity=64", "replay.seq_len=6", "replay.burn_in=2", "replay.min_size=8"]
    cfg = load_config(overrides=overrides, environ={})
    return LearnerCore(cfg, tmp_path_factory.mktemp("learner"))


def test_replayed_experience_is_refused_and_only_valid_sequences_enter_the_replay(learner: Any) -> None:
    geom = Geometry(seq_len=6, frame_size=85, state_size=learner.learner.online.state_size)
    w = Wire(geom, actor="actor-0")
    rng = np.random.default_rng(3)
    good = [w.valid("experience", rng) for _ in range(3)]
    learner.policy_version = max(learner.policy_version, 50)  # has published the versions they were played by
    n_good = sum(len(msgpack.unpackb(p)["sequences"]) for p in good)
    bad = [mutate(m, "experience", w, random.Random(i)) for i, m in enumerate(MUTATIONS) if m != "oversized"]
    bad = [p for p in bad if p is not None]
    before, rejected, steps = len(learner.replay), learner.rejects.total, learner.env_steps
    added = learner.ingest([good[0], *bad, good[1], good[0], good[1], good[2], good[2]])
    assert added == n_good and len(learner.replay) == before + n_good
    assert learner.rejects.total - rejected == len(bad) + 3  # the malformed ones and the 3 repeats
    assert learner.rejects.counts()["experience replay"] == 3
    assert learner.env_steps > steps
    for i in range(before, len(learner.replay)):  # nothing non-finite got in
        assert np.isfinite(learner.replay.rewards[i]).all() and np.isfinite(learner.replay.state[i]).all()


def test_monitor_refuses_replayed_episodes_heartbeats_and_stats(tmp_path: Path) -> None:
    from services.monitor.service import Inbound, MonitorCore

    run = "fuzz"
    core = MonitorCore(load_config(overrides=[f"net.run={run}"], environ={}), tmp_path, now=0.0)
    rec = schema.EpisodeRecord("a1", 1, True, 10, 40, 80.0, 3, "eval")
    ep = codec.encode_episode(rec)
    beat = codec.encode_heartbeat(schema.Heartbeat("actor", "a1", env_steps=40, rejected_messages=2))
    stats = codec.encode_stats(schema.LearnerStats(updates=4, rejected_messages=5))
    items = [
        Inbound("episode", keys.episode(run, "a1"), ep),
        Inbound("heartbeat", keys.heartbeat(run, "actor", "a1"), beat),
        Inbound("stats", keys.stats(run), stats),
    ]
    for item in [*items, *items, items[0]]:
        core.handle(item, now=1.0)
    s = core.summary(now=2.0)
    assert s["eval"]["episodes"] == 1 and s["actors"]["a1"]["episodes"] == 1
    assert s["monitor"]["reject_reasons"] == {"episode": 2, "heartbeat": 1, "stats": 1}
    assert s["actors"]["a1"]["rejected_messages"] == 2
    assert s["rejected_by_role"] == {"monitor": 4, "learner": 5, "actor": 2}
    assert s["rejected_messages"] == 11
    # A second, different episode of the same actor is a new message, not a replay.
    core.handle(
        Inbound(
            "episode",
            keys.episode(run, "a1"),
            codec.encode_episode(rec.__class__("a1", 2, False, 30, 120, -20.0, 3, "eval")),
        ),
        now=3.0,
    )
    assert core.summary(now=4.0)["eval"]["episodes"] == 2
    core.close()


# ------------------------------------------------------------------------------ no code runs on load


class Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_on_the_wire_is_bytes_never_code(tmp_path: Path, model_tensors: Any) -> None:
    marker = tmp_path / "pwned"
    blob = pickle.dumps(Evil(marker))
    _, tensors = model_tensors
    tree = msgpack.unpackb(codec.encode_weights(1, "ncp", tensors))
    name = next(iter(tree["tensors"]))
    for arr in (
        {"dtype": "object", "shape": [1], "data": blob},  # numpy would unpickle an object array
        {"dtype": "uint8", "shape": [len(blob)], "data": blob},  # bytes, shape fits: still no pickle
    ):
        tree["tensors"][name] = arr
        assert only_wire_errors("weights", msgpack.packb(tree))
    ext = msgpack.packb({"v": 1, "kind": "weights", "tensors": msgpack.ExtType(1, blob)})
    assert only_wire_errors("weights", ext)
    for kind in KINDS:
        assert only_wire_errors(kind, blob)
    assert not marker.exists()


def test_nothing_in_the_code_can_unpickle_or_load_code() -> None:
    """The only deserialisers of data: msgpack/JSON (common/wire/codec.py), torch.load with
    weights_only=True (common/learning/checkpoint.py). No pickle.load(s), no np.load with pickles, no
    weights_only=False, no yaml.load, marshal, shelve, dill or joblib anywhere in common/ or services/."""
    banned = re.compile(
        r"pickle\.loads?\(|Unpickler|allow_pickle\s*=\s*True|weights_only\s*=\s*False\s*[,)]|yaml\.load\(|"
        r"\bmarshal\b|\bshelve\b|\bdill\b|\bjoblib\b|\bcloudpickle\b"
    )
    torch_load = re.compile(r"torch\.load\(([^)]*)\)")
    calls = []
    for path in sorted([*REPO.glob("common/**/*.py"), *REPO.glob("services/**/*.py")]):
        text = path.read_text()
        assert not banned.search(text), f"{path}: {banned.search(text)}"
        for m in torch_load.finditer(text):
            assert "weights_only=True" in m.group(1), f"{path}: {m.group(0)}"
            calls.append(path.name)
    assert set(calls) == {"checkpoint.py"}  # the one module that reads torch files
