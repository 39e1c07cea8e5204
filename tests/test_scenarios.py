"""The scenario registry against the real ViZDoom install."""

from __future__ import annotations

import pytest

from common import scenarios
from common.scenarios import ScenarioError


def test_every_registered_scenario_reads_from_its_own_cfg() -> None:
    for name in scenarios.SCENARIOS:
        spec = scenarios.spec(name)
        assert spec.num_actions >= 2, name
    assert scenarios.spec("basic").buttons == ("MOVE_LEFT", "MOVE_RIGHT", "ATTACK")
    assert scenarios.spec("basic").episode_timeout_tics == 300
    assert scenarios.spec("deadly_corridor").num_actions == 7
    assert scenarios.spec("take_cover").episode_timeout_tics == 0  # no limit: it ends when the player dies


def test_an_unknown_scenario_names_the_known_ones() -> None:
    with pytest.raises(ScenarioError, match="known: basic, defend_the_center"):
        scenarios.get("nope")


def test_the_table_has_a_row_per_scenario() -> None:
    rows = scenarios.table()
    assert [r[0] for r in rows] == list(scenarios.SCENARIOS)
    assert all(len(r) == 7 for r in rows)
