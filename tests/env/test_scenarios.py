"""The scenario registry and the env on every scenario, against the real ViZDoom install (short,
seeded episodes)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from common import scenarios
from common.config import EnvConfig, load_config
from common.env.doom import ENV_ID, ENV_IDS, DoomEnv, env_id
from common.scenarios import ScenarioError

REPO = Path(__file__).resolve().parents[2]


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


def test_the_random_scores_are_the_measured_ones() -> None:
    """``ncpdoom scenarios``' random column is docs/results/scenarios/random-policy.json's mean score,
    rounded as the docs print it (1 decimal from 10 up, 2 below): one number, one source."""
    measured = json.loads((REPO / "docs" / "results" / "scenarios" / "random-policy.json").read_text())
    assert set(measured["scenarios"]) == set(scenarios.SCENARIOS)
    for name, s in scenarios.SCENARIOS.items():
        mean = measured["scenarios"][name]["mean_score"]
        assert s.random_score == round(mean, 1 if abs(mean) >= 10 else 2), (name, s.random_score, mean)


def test_the_table_has_a_row_per_scenario() -> None:
    rows = scenarios.table()
    assert [r[0] for r in rows] == list(scenarios.SCENARIOS)
    assert all(len(r) == 7 for r in rows)


# -- the env on every scenario (real ViZDoom, short seeded episodes) ------------------------------------


def _env_cfg(name: str, *sets: str) -> EnvConfig:
    return load_config(overrides=[f"env.scenario={name}", *sets], environ={}).env


def _play(env: DoomEnv, seed: int, max_steps: int = 10_000) -> tuple[bool, bool, dict]:
    """One episode of seeded uniform random actions: (terminated, truncated, last info)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(max_steps):
        _, _, terminated, truncated, info = env.step(int(rng.integers(env.num_actions)))
        if terminated or truncated:
            return terminated, truncated, info
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_every_scenario_starts_and_steps_with_its_own_actions(name: str) -> None:
    cfg = _env_cfg(name)
    env = DoomEnv(cfg, seed=3)
    try:
        assert env.num_actions == env.action_space.n == scenarios.spec(name).num_actions  # type: ignore[attr-defined]
        obs, info = env.reset(seed=3)
        assert obs.shape == (85, 85) and obs.dtype == np.uint8
        assert {"success", "tics", "steps", "score", "kills", "health", "dead", "aborted"} <= set(info)
        for action in range(env.num_actions):
            obs, reward, _, _, info = env.step(action)
            assert obs.shape == (85, 85) and isinstance(reward, float)
        assert info["steps"] == env.num_actions and not info["aborted"]
        with pytest.raises(ValueError, match="action must be one of"):
            env.step(env.num_actions)
    finally:
        env.close()


def test_the_episode_limit_is_the_cfg_s_or_the_scenario_s_cap() -> None:
    assert _env_cfg("basic").timeout_tics == 300
    assert _env_cfg("defend_the_center").timeout_tics == 2100  # its .cfg
    assert _env_cfg("take_cover").timeout_tics == 2100  # no limit in its .cfg: the scenario's cap
    assert _env_cfg("defend_the_line").timeout_tics == 2100
    assert EnvConfig(scenario="take_cover").timeout_tics == 2100  # without load_config too
    assert _env_cfg("take_cover", "env.timeout_tics=400").timeout_tics == 400  # the user still wins
    for name, s in scenarios.SCENARIOS.items():
        assert scenarios.spec(name).episode_timeout_tics or "env.timeout_tics" in s.settings, name


def _episodes(name: str, n: int) -> list:
    """``n`` seeded episodes of ``name`` played by ``_play``, in one env."""
    env = DoomEnv(_env_cfg(name), seed=1)
    try:
        return [_play(env, seed) for seed in range(n)]
    finally:
        env.close()


def test_kill_rule_on_real_episodes() -> None:
    for terminated, truncated, info in _episodes("defend_the_center", 4):
        assert terminated and not truncated and info["dead"]  # the player dies: ended by the game
        assert info["success"] and info["kills"] > 0 and info["health"] <= 0  # a kill before dying
    for terminated, truncated, info in _episodes("predict_position", 3):
        # the one rocket missed: the map ends the episode, the player alive, no kill, no success
        assert terminated and not truncated and not info["dead"]
        assert info["kills"] == 0 and not info["success"] and info["tics"] < 300


def test_survive_rule_on_real_episodes() -> None:
    env = DoomEnv(_env_cfg("take_cover", "env.timeout_tics=60"), seed=1)  # a short cap, to reach it
    try:
        terminated, truncated, info = _play(env, 0)
        assert truncated and not terminated and not info["dead"] and info["success"]  # alive at the cap
        assert info["tics"] == 60 and info["health"] > 0
    finally:
        env.close()
    env = DoomEnv(_env_cfg("take_cover"), seed=1)
    try:
        terminated, truncated, info = _play(env, 0)  # random: dead long before 2,100 tics
        assert terminated and not truncated and info["dead"] and not info["success"]
    finally:
        env.close()


def test_goal_rule_on_real_episodes() -> None:
    env = DoomEnv(_env_cfg("my_way_home"), seed=1)
    try:
        terminated, truncated, info = _play(env, 15)  # this seeded random walk reaches the vest
        assert terminated and not truncated and not info["dead"] and info["success"]
        assert info["tics"] < 2100 and info["score"] > 0.5
        terminated, truncated, info = _play(env, 0)  # this one does not: the time limit
        assert truncated and not terminated and not info["success"] and info["tics"] == 2100
    finally:
        env.close()
    env = DoomEnv(_env_cfg("deadly_corridor"), seed=1)
    try:
        terminated, truncated, info = _play(env, 0)  # dies on the way: ended by the game, no goal
        assert terminated and info["dead"] and not info["success"]
    finally:
        env.close()


def test_a_gymnasium_id_per_scenario() -> None:
    assert ENV_ID == "ncpdoom/DoomBasic-v0" == ENV_IDS["basic"]
    assert env_id("defend_the_center") == "ncpdoom/DoomDefendTheCenter-v0"
    assert env_id("health_gathering_supreme") == "ncpdoom/DoomHealthGatheringSupreme-v0"
    assert all(i in gym.registry for i in ENV_IDS.values())
    e = gym.make("ncpdoom/DoomTakeCover-v0", cfg=EnvConfig(frame_skip=2), seed=1)
    try:
        env = e.unwrapped
        assert isinstance(env, DoomEnv) and env.cfg.scenario == "take_cover" and env.cfg.frame_skip == 2
        assert env.cfg.timeout_tics == 2100 and e.action_space.n == 2  # type: ignore[attr-defined]
        e.reset(seed=1)
        e.step(1)
    finally:
        e.close()
    with pytest.raises(ValueError, match="runs take_cover"):
        gym.make("ncpdoom/DoomTakeCover-v0", cfg=EnvConfig(scenario="basic"))


def test_a_scenario_with_delta_buttons_is_refused_at_start(monkeypatch, tmp_path) -> None:
    import vizdoom as vzd

    from common.config import ConfigError

    cfg = (Path(vzd.scenarios_path) / "basic.cfg").read_text()
    (tmp_path / "basic.cfg").write_text(cfg.replace("ATTACK", "ATTACK\n        TURN_LEFT_RIGHT_DELTA"))
    monkeypatch.setattr(vzd, "scenarios_path", str(tmp_path))
    scenarios.spec.cache_clear()
    try:
        with pytest.raises(
            ScenarioError, match="delta buttons TURN_LEFT_RIGHT_DELTA cannot be one-hot actions"
        ):
            scenarios.spec("basic")
        with pytest.raises(ConfigError, match=r"env\.scenario: .*delta buttons TURN_LEFT_RIGHT_DELTA"):
            load_config(environ={})
    finally:
        monkeypatch.undo()
        scenarios.spec.cache_clear()


def test_every_scenario_s_settings_are_config_fields_and_apply() -> None:
    """A setting added to common/scenarios.py with a typo or a bad value fails here, not in a run."""
    for name, s in scenarios.SCENARIOS.items():
        cfg = load_config(overrides=[f"env.scenario={name}"], environ={}).to_dict()
        for dotted, value in s.settings.items():
            section, field = dotted.split(".")
            assert cfg[section][field] == value, (name, dotted)
    # basic: only the two settings chosen on training seeds (common/scenarios.py, docs/perf/tune/)
    assert dict(scenarios.get("basic").settings) == {"learn.lr": 2e-3, "learn.replay_ratio": 6.0}


def test_the_success_reward_follows_the_scenario_s_rule() -> None:
    env = DoomEnv(_env_cfg("take_cover", "env.timeout_tics=60", "env.reward=success"), seed=1)
    try:
        env.reset(seed=0)
        rng, rewards = np.random.default_rng(0), []
        while True:
            _, reward, terminated, truncated, info = env.step(int(rng.integers(env.num_actions)))
            rewards.append(reward)
            if terminated or truncated:
                break
        assert info["success"] and rewards[-1] == 1.0 and sum(rewards) == 1.0  # alive at the cap
    finally:
        env.close()
