"""A checkpoint and a weights message record the scenario they were trained on; another scenario
refuses them. Real learner cores, real checkpoint files, real weights messages."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import msgpack
import pytest
from helpers import random_sequences

from common.agent.inference import InferenceCore
from common.agent.weights_gate import WeightsInbox
from common.config import load_config
from common.learning.checkpoint import CheckpointError, checkpoint_scenario, load_checkpoint
from common.learning.learner import LearnerCore
from common.wire import admission, codec
from services.experiments.sources import from_checkpoint

REPO = Path(__file__).resolve().parents[2]
OLD_BASIC = REPO / "docs/results/ncp-3min/latest.pt"  # written before checkpoints recorded a scenario


def tiny(scenario: str, **over: Any) -> Any:
    return load_config(
        overrides={
            "env.scenario": scenario,
            "model.name": "gru",
            "replay.seq_len": 4,
            "replay.burn_in": 1,
            "replay.capacity": 64,
            "replay.min_size": 1,
            "learn.batch_size": 2,
            "learn.device": "cpu",
            **over,
        },
        environ={},
    )


def trained_core(scenario: str, run_dir: Path) -> LearnerCore:
    cfg = tiny(scenario)
    core = LearnerCore(cfg, run_dir)
    seqs = random_sequences(4, cfg, core.state_size, seed=1)
    assert core.ingest([codec.encode_experience("a0", seqs, scenario)]) == 4
    core.train_once()
    return core


def test_a_checkpoint_records_its_scenario_and_another_scenario_refuses_it(tmp_path: Path) -> None:
    core = trained_core("take_cover", tmp_path)  # 2 actions
    path = core.checkpoint()
    assert path is not None
    data = load_checkpoint(path)
    assert checkpoint_scenario(data) == ("take_cover", 2)
    assert data["counters"]["scenario"] == "take_cover" and data["counters"]["num_actions"] == 2
    # resuming on the same scenario works; on another, the learner refuses before loading anything
    assert LearnerCore(tiny("take_cover"), tmp_path).learner.updates == 1
    with pytest.raises(
        CheckpointError, match=r"trained on scenario take_cover \(2 actions\); refusing to resume"
    ):
        LearnerCore(tiny("basic"), tmp_path)
    # evaluating: the checkpoint's own scenario by default, another one refused
    loaded = from_checkpoint(path)
    assert loaded.cfg.env.scenario == "take_cover" and loaded.model.num_actions == 2
    with pytest.raises(CheckpointError, match="refusing to evaluate it on defend_the_center"):
        from_checkpoint(path, ["env.scenario=defend_the_center"])


def test_a_checkpoint_from_before_issue_17_is_basic_s(tmp_path: Path) -> None:
    data = load_checkpoint(OLD_BASIC)
    assert "scenario" not in data["counters"] and "scenario" not in data["config"]["env"]
    assert checkpoint_scenario(data) == ("basic", 3)
    assert from_checkpoint(OLD_BASIC).cfg.env.scenario == "basic"
    with pytest.raises(
        CheckpointError, match=r"trained on scenario basic .*refusing to evaluate it on take_cover"
    ):
        from_checkpoint(OLD_BASIC, ["env.scenario=take_cover"])


def test_eval_refuses_a_checkpoint_of_another_scenario_in_one_line(capsys) -> None:
    from services.cli import main

    code = main(["eval", "--checkpoint", str(OLD_BASIC), "--scenario", "defend_the_center", "--tests", "1"])
    err = capsys.readouterr().err
    assert code != 0 and "trained on scenario basic" in err and "Traceback" not in err


def test_weights_for_another_scenario_are_rejected_counted_and_never_loaded(tmp_path: Path, caplog) -> None:
    core = trained_core("defend_the_center", tmp_path)  # 3 actions, like basic: same shapes
    payload = core.encode_weights()
    assert msgpack.unpackb(payload)["scenario"] == "defend_the_center"
    basic = InferenceCore(tiny("basic"))
    rejects = admission.RejectCounter(logging.getLogger("test.weights"))
    inbox = WeightsInbox(basic, "gru", rejects, basic.cfg.env.scenario)
    before = {k: v.clone() for k, v in basic.model.state_dict().items()}
    with caplog.at_level("WARNING"):
        assert not inbox.offer(payload)
    assert rejects.total == 1 and inbox.gate.last == -1 and basic.policy_version == 0
    assert all((v == basic.model.state_dict()[k]).all() for k, v in before.items())  # never loaded
    assert "for scenario 'defend_the_center', this process runs 'basic'" in caplog.text
    same = InferenceCore(tiny("defend_the_center"))
    assert WeightsInbox(same, "gru", admission.RejectCounter(), "defend_the_center").offer(payload)
    assert same.policy_version == 1
    # a message that carries no scenario is basic's
    tree = msgpack.unpackb(payload)
    del tree["scenario"]
    old = msgpack.packb(tree)
    assert codec.decode_weights(old, model_name="gru").scenario == "basic"
    with pytest.raises(codec.WireError, match="for scenario 'basic'"):
        codec.decode_weights(old, model_name="gru", scenario="defend_the_center")


def test_the_eval_json_records_the_scenario_kills_and_health() -> None:
    from common.agent.evaluation import ModelPolicy, check_eval_json, run_tests
    from common.agent.models import model_for

    cfg = tiny("defend_the_center", **{"env.timeout_tics": 80})  # short episodes: the cap ends them
    report = run_tests(cfg.env, ModelPolicy(model_for(cfg)), tests=1, episodes=2, seed=3)
    obj = report.to_json()
    check_eval_json(obj)
    assert obj["scenario"] == "defend_the_center"
    assert {"mean_kills", "mean_health"} <= set(obj["overall"]) and obj["overall"]["mean_health"] > 0
    assert all({"kills", "health"} <= set(e) for e in obj["episodes"])


def test_experience_from_games_of_another_scenario_is_rejected_and_counted(tmp_path: Path) -> None:
    cfg = tiny("defend_the_center")  # 3 actions, like basic: only the scenario tells them apart
    core = LearnerCore(cfg, tmp_path)
    seqs = random_sequences(4, cfg, core.state_size, seed=2)
    assert core.ingest([codec.encode_experience("a0", seqs, "basic")]) == 0
    assert core.rejects.total == 1 and len(core.replay) == 0
    assert core.ingest([codec.encode_experience("a0", seqs, "defend_the_center")]) == 4
    # a message that carries no scenario is basic's
    tree = msgpack.unpackb(codec.encode_experience("a0", seqs), raw=False)
    del tree["scenario"]
    old = msgpack.packb(tree, use_bin_type=True)
    geometry = {"seq_len": 4, "frame_size": 85, "state_size": core.state_size}
    assert codec.decode_experience(old, **geometry).scenario == "basic"
    assert core.ingest([old]) == 0 and core.rejects.total == 2
