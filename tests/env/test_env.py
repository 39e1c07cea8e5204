"""The environment on the real ViZDoom basic scenario."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import psutil
import pytest
import vizdoom as vzd

import common.env.doom as env_module
from common import scenarios
from common.config import ConfigError, EnvConfig, load_config
from common.env.doom import ENV_ID, DoomEnv, EnvStartError
from common.env.preprocess import add_pixel_noise

LEFT, RIGHT, SHOOT = 0, 1, 2
_INSTALLED = vzd.scenarios_path


def horizontal_shift(before: np.ndarray, after: np.ndarray, max_shift: int = 20) -> int:
    """The shift s (pixels, + = content moved right) that best maps ``before`` onto ``after``."""
    a, b = before.astype(float), after.astype(float)
    width = a.shape[1]

    def cost(s: int) -> float:
        if s >= 0:
            return float(np.abs(b[:, s:] - a[:, : width - s]).mean())
        return float(np.abs(b[:, :s] - a[:, -s:]).mean())

    return min(range(-max_shift, max_shift + 1), key=cost)


@pytest.fixture(scope="module")
def env():
    e = DoomEnv(EnvConfig(), seed=5)
    yield e
    e.close()


def test_spaces_and_observation(env) -> None:
    obs, info = env.reset(seed=5)
    assert env.action_space == gym.spaces.Discrete(3)
    assert obs.shape == (85, 85) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert set(info) >= {"success", "tics", "steps", "score", "kills"}
    assert info["steps"] == 0 and info["tics"] == 0


@pytest.mark.parametrize(("action", "sign"), [(LEFT, +1), (RIGHT, -1), (SHOOT, 0)])
def test_action_semantics(env, action: int, sign: int) -> None:
    """Strafing left moves the scene right in the view, right moves it left, shooting not at all.

    Measured on the upper half of the frame (walls and ceiling): the weapon sprite bobs while walking.
    """
    first, _ = env.reset(seed=5)
    obs = first
    for _ in range(6):
        obs, *_ = env.step(action)
    shift = horizontal_shift(first[:45], obs[:45])
    if sign == 0:
        assert shift == 0
    else:
        assert np.sign(shift) == sign and abs(shift) >= 6


def test_time_limit_300_tics(env) -> None:
    env.reset(seed=1)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(LEFT)
        steps += 1
    assert truncated and not terminated and not info["success"]
    assert info["tics"] == 300
    assert steps == 300 // env.cfg.frame_skip == info["steps"]
    assert info["score"] == pytest.approx(-300.0, abs=6)  # -1 per living tic


def _play_until_kill(e: DoomEnv, seed: int) -> list[tuple[float, dict, bool]]:
    rng = np.random.default_rng(seed)
    e.reset(seed=seed)
    trace, done = [], False
    while not done:
        _, reward, terminated, truncated, info = e.step(int(rng.integers(3)))
        trace.append((reward, dict(info), terminated))
        done = terminated or truncated
    return trace


def test_success_reward_only_on_the_kill() -> None:
    e = DoomEnv(EnvConfig(reward="success"), seed=0)
    try:
        kills_seen = 0
        for seed in range(12):
            trace = _play_until_kill(e, seed)
            rewards = [r for r, _, _ in trace]
            final_info = trace[-1][1]
            if final_info["success"]:
                kills_seen += 1
                assert rewards[-1] == 1.0 and trace[-1][2]  # the killing step terminates
                assert all(r == 0.0 for r in rewards[:-1])
                assert final_info["kills"] == 1
            else:
                assert all(r == 0.0 for r in rewards)
        assert 2 <= kills_seen <= 11  # a random policy kills in about half the episodes
    finally:
        e.close()


def test_native_reward_is_the_scaled_score(env) -> None:
    trace = _play_until_kill(env, 3)
    total = sum(r for r, _, _ in trace)
    assert total == pytest.approx(trace[-1][1]["score"] * env.cfg.reward_scale)


def test_noise_sigma_measured_on_the_frames() -> None:
    """The old noise test, kept by name: noise on the engine's 160x120 GRAY8 render."""
    clean = DoomEnv(EnvConfig(), seed=9)
    noisy = DoomEnv(EnvConfig(noise_sigma=50, frame_source="render"), seed=9)
    try:
        diffs = []
        for e in (clean, noisy):
            e.reset(seed=9)
        for _ in range(5):
            clean.step(RIGHT)
            noisy.step(RIGHT)
            np.testing.assert_array_equal(clean.clean_frame, noisy.clean_frame)  # same game, seeded
            clean_raw, noisy_raw = clean.raw_frame, noisy.raw_frame
            assert clean_raw is not None and noisy_raw is not None
            base = clean_raw.astype(float)
            unclipped = (base > 60) & (base < 195)  # where clipping at 0/255 cannot bite
            diffs.append((noisy_raw.astype(float) - base)[unclipped])
        measured = np.concatenate(diffs).std()
        assert measured == pytest.approx(50.0, rel=0.05)
        assert clean.raw_frame is not None and clean.clean_frame is not None
        assert np.array_equal(clean.raw_frame, clean.clean_frame)  # sigma 0 leaves frames alone
    finally:
        clean.close()
        noisy.close()


def test_same_seed_same_episode() -> None:
    a, b = DoomEnv(EnvConfig(), seed=4), DoomEnv(EnvConfig(), seed=4)
    try:
        oa, _ = a.reset(seed=4)
        ob, _ = b.reset(seed=4)
        np.testing.assert_array_equal(oa, ob)
        for action in [LEFT, LEFT, SHOOT, RIGHT]:
            oa, *_ = a.step(action)
            ob, *_ = b.step(action)
            np.testing.assert_array_equal(oa, ob)
    finally:
        a.close()
        b.close()


def test_engine_crash_recreates_the_game() -> None:
    e = DoomEnv(EnvConfig(), seed=2)
    try:
        e.reset(seed=2)
        e.step(LEFT)
        engines = [p for p in psutil.Process().children(recursive=True) if p.name() == "vizdoom"]
        assert engines, "the ViZDoom engine should be a child process"
        for p in engines:
            os.kill(p.pid, signal.SIGKILL)
        _, reward, terminated, truncated, info = e.step(LEFT)
        assert info["aborted"] and truncated and not terminated and reward == 0.0
        assert e.engine_restarts == 1
        obs, info = e.reset()
        assert obs.shape == (85, 85) and not info["aborted"]
        _, _, _, _, info = e.step(RIGHT)
        assert info["steps"] == 1 and not info["aborted"]
    finally:
        e.close()


def test_engine_crash_between_episodes_restarts_without_aborting(caplog: pytest.LogCaptureFixture) -> None:
    e = DoomEnv(EnvConfig(), seed=3)
    try:
        e.reset(seed=3)
        for p in psutil.Process().children(recursive=True):
            if p.name() == "vizdoom":
                os.kill(p.pid, signal.SIGKILL)
        with caplog.at_level("WARNING", logger=env_module.log.name):
            _, info = e.reset()  # new_episode meets the dead engine: restart, then a fresh episode
        assert e.engine_restarts == 1 and not info["aborted"] and info["steps"] == 0
        assert "crashed during new_episode" in caplog.text
        _, _, _, _, info = e.step(RIGHT)
        assert info["steps"] == 1 and not info["aborted"]
    finally:
        e.close()


@pytest.fixture
def scenarios_dir(monkeypatch, tmp_path):
    """ViZDoom's scenarios folder moved to an empty ``tmp_path`` (the .cfg reads are cached: cleared)."""
    monkeypatch.setattr(vzd, "scenarios_path", str(tmp_path))
    scenarios.spec.cache_clear()
    yield tmp_path
    monkeypatch.undo()
    scenarios.spec.cache_clear()


def test_clear_error_when_the_scenario_is_not_installed(scenarios_dir) -> None:
    cfg = EnvConfig.model_construct()  # valid when it was made; the install then lost its .cfg
    with pytest.raises(EnvStartError, match=r"^scenario basic: .*basic\.cfg is not in the ViZDoom install$"):
        DoomEnv(cfg)
    with pytest.raises(ConfigError, match=r"env\.scenario: .*basic\.cfg is not in the ViZDoom install"):
        load_config(environ={})  # every process refuses it at start, in one line


def test_clear_error_when_vizdoom_cannot_start(scenarios_dir) -> None:
    # the real .cfg without its map (basic.wad, next to it in the install)
    shutil.copy(Path(_INSTALLED) / "basic.cfg", scenarios_dir / "basic.cfg")
    cfg = EnvConfig()
    with pytest.raises(EnvStartError, match="failed to start the basic scenario"):
        DoomEnv(cfg)


def test_registered_with_gymnasium() -> None:
    e = gym.make(ENV_ID, cfg=EnvConfig(frame_skip=2), seed=1)
    try:
        obs, _ = e.reset(seed=1)
        assert obs.shape == (85, 85)
        assert isinstance(e.unwrapped, DoomEnv) and e.unwrapped.cfg.frame_skip == 2
    finally:
        e.close()


def test_training_noise_range_draws_a_sigma_per_episode() -> None:
    e = DoomEnv(EnvConfig(noise_sigma=10, noise_sigma_max=50), seed=3)
    try:
        sigmas = []
        for _ in range(6):
            e.reset()
            sigmas.append(e.noise_sigma)
        assert all(10 <= s <= 50 for s in sigmas) and len(set(sigmas)) == 6
        fixed = DoomEnv(EnvConfig(noise_sigma=50), seed=3)
        fixed.reset()
        assert fixed.noise_sigma == 50
        fixed.close()
    finally:
        e.close()


def _noise_at_input(cfg: EnvConfig, frames: int = 12) -> tuple[float, float, dict]:
    """(std of the noise drawn on the raw frame, std of the noise left on the 85x85 input, env.noise):
    the same game seeded twice, once without noise through the same frame source."""
    source = "paper" if cfg.frame_source == "auto" else cfg.frame_source  # auto is paper with noise
    clean = DoomEnv(cfg.model_copy(update={"noise_sigma": 0.0, "frame_source": source}), seed=9)
    noisy = DoomEnv(cfg, seed=9)
    rng = np.random.default_rng(2)
    raw, small = [], []
    try:
        clean.reset(seed=9)
        noisy.reset(seed=9)
        for _ in range(frames):
            o_clean, *_ = clean.step(RIGHT)
            o_noisy, *_ = noisy.step(RIGHT)
            np.testing.assert_array_equal(clean.clean_frame, noisy.clean_frame)  # same game, same frame
            frame = clean.clean_frame
            assert frame is not None
            base = frame.astype(float)
            unclipped = (base > 60) & (base < 195)  # where clipping at 0/255 cannot bite
            drawn = add_pixel_noise(frame, cfg.noise_sigma, rng).astype(float)
            raw.append((drawn - base)[unclipped])
            small.append((o_noisy.astype(float) - o_clean.astype(float)).ravel())
        spec = noisy.noise
    finally:
        clean.close()
        noisy.close()
    return float(np.concatenate(raw).std()), float(np.concatenate(small).std()), spec


def test_paper_state_noise_goes_on_the_320x240_rgb_frame() -> None:
    """The default for noise: the paper's State-node frame. The noise is sigma 50 per RGB channel, and
    gray conversion plus the area resize leave about 9 on the network's input; on the 160x120 gray render
    the same sigma leaves about 22 (the harsher test of before)."""
    raw, at_input, spec = _noise_at_input(EnvConfig(noise_sigma=50))
    assert spec == {"sigma": 50.0, "width": 320, "height": 240, "format": "RGB24"}
    assert raw == pytest.approx(50.0, rel=0.05)
    assert 7.5 < at_input < 10.5
    _, render_input, render_spec = _noise_at_input(EnvConfig(noise_sigma=50, frame_source="render"))
    assert render_spec == {"sigma": 50.0, "width": 160, "height": 120, "format": "GRAY8"}
    assert 19.0 < render_input < 25.0
    assert render_input > 2 * at_input


def test_frame_source_renders_full_size_only_where_noise_needs_it() -> None:
    plain = DoomEnv(EnvConfig(), seed=1)
    paper = DoomEnv(EnvConfig(frame_source="paper"), seed=1)
    noisy = DoomEnv(EnvConfig(noise_sigma=10), seed=1)
    try:
        for e in (plain, paper, noisy):
            obs, _ = e.reset(seed=1)
            assert obs.shape == (85, 85) and obs.dtype == np.uint8
        assert plain.clean_frame is not None and paper.clean_frame is not None and paper.raw_frame is not None
        assert noisy.clean_frame is not None
        assert plain.clean_frame.shape == (120, 160) and not plain.paper_state
        assert paper.clean_frame.shape == (240, 320, 3) and paper.paper_state
        assert paper.raw_frame.shape == (240, 320)  # the gray frame the agent sees, before the resize
        assert noisy.clean_frame.shape == (240, 320, 3)
        assert paper.noise == {"sigma": 0.0, "width": 320, "height": 240, "format": "RGB24"}
        assert plain.noise == {"sigma": 0.0, "width": 160, "height": 120, "format": "GRAY8"}
    finally:
        for e in (plain, paper, noisy):
            e.close()


def test_basic_ends_as_before_issue_17() -> None:
    """On basic the general rule (terminated: ended by the game; truncated: the time limit) is the old
    one, terminated exactly when the monster is killed: 10 seeded random episodes (200 checked once)."""
    e = DoomEnv(EnvConfig(), seed=1)
    try:
        for seed in range(10):
            rng = np.random.default_rng(seed)
            e.reset(seed=seed)
            while True:
                _, _, terminated, truncated, info = e.step(int(rng.integers(3)))
                if terminated or truncated:
                    break
            assert terminated == (info["kills"] > 0) == info["success"], seed
            assert truncated == (info["kills"] == 0) and (not truncated or info["tics"] == 300), seed
            assert not info["dead"] and info["health"] == 100.0
    finally:
        e.close()


def test_novelty_reward_pays_once_per_new_square_and_leaves_the_score_alone() -> None:
    """my_way_home with the exploration shaping: turning on the spot enters no new square (no bonus);
    walking does, and each square pays once per episode; the score is the game's, as without it."""
    cfg = EnvConfig(scenario="my_way_home", reward_scale=1.0, novelty_reward=0.05, novelty_cell=64.0)
    unshaped = cfg.model_copy(update={"novelty_reward": 0.0})
    env, plain = DoomEnv(cfg, seed=3), DoomEnv(unshaped, seed=3)
    turn_left, forward = 0, 2  # my_way_home's buttons: TURN_LEFT, TURN_RIGHT, MOVE_FORWARD, ...
    try:
        env.reset(seed=3)
        plain.reset(seed=3)
        bonuses, squares = [], {env.novelty_square()}
        rng = np.random.default_rng(3)
        for step in range(120):
            action = turn_left if step < 10 else (forward if rng.random() < 0.6 else int(rng.integers(5)))
            _, reward, terminated, truncated, info = env.step(action)
            _, plain_reward, *_, plain_info = plain.step(action)
            assert info["score"] == plain_info["score"]  # the same game: shaping changes only the reward
            bonus = reward - plain_reward
            assert bonus == pytest.approx(0.05) or bonus == pytest.approx(0.0), bonus
            if step < 10:
                assert bonus == pytest.approx(0.0), "turning on the spot entered a new square"
            if terminated or truncated:
                break
            square = env.novelty_square()
            assert (bonus > 0) == (square not in squares), step
            squares.add(square)
            bonuses.append(bonus)
        assert sum(b > 0 for b in bonuses) >= 2, "walking for 110 steps entered fewer than 2 new squares"
    finally:
        env.close()
        plain.close()


@contextlib.contextmanager
def shaped_and_plain(cfg: EnvConfig, **plain: float) -> Iterator[tuple[DoomEnv, DoomEnv, dict[str, Any]]]:
    """Two games on seed 5, reset: one with ``cfg``'s shaping, one with the ``plain`` fields switched off;
    and the first one's reset info."""
    env, other = DoomEnv(cfg, seed=5), DoomEnv(cfg.model_copy(update=plain), seed=5)
    try:
        _, info = env.reset(seed=5)
        other.reset(seed=5)
        yield env, other, info
    finally:
        env.close()
        other.close()


def lockstep(env: DoomEnv, plain: DoomEnv, steps: int) -> Iterator[tuple[int, float, float, dict[str, Any]]]:
    """Both games stepped on the same seeded random actions until either's episode ends: each step's
    action, the two rewards and the first game's info (the score must be the same in both)."""
    rng = np.random.default_rng(5)
    for _ in range(steps):
        action = int(rng.integers(3))
        _, reward, terminated, truncated, info = env.step(action)
        _, plain_reward, *_, plain_info = plain.step(action)
        assert info["score"] == plain_info["score"]  # the same game: shaping changes only the reward
        yield action, float(reward), float(plain_reward), info
        if terminated or truncated:
            return


def test_health_reward_adds_the_health_change_and_leaves_the_score_alone() -> None:
    """health_gathering's acid floor costs health every few tics and a medkit gives it back: with the
    shaping on, each step's reward is the scaled score change plus health_reward per point of health."""
    cfg = EnvConfig(scenario="health_gathering", reward_scale=0.01, health_reward=0.05)
    with shaped_and_plain(cfg, health_reward=0.0) as (env, plain, info):
        health, changed = info["health"], 0
        for _, reward, plain_reward, info in lockstep(env, plain, 150):
            assert reward == pytest.approx(plain_reward + 0.05 * (info["health"] - health))
            changed += info["health"] != health
            health = info["health"]
        assert changed > 0, "no step changed the health"


def test_ammo_reward_charges_each_round_fired_and_leaves_the_score_alone() -> None:
    """defend_the_center starts with 26 pistol rounds: with the shaping on, each step's reward is the
    score change minus ammo_reward per round that left the gun in it."""
    cfg = EnvConfig(scenario="defend_the_center", reward_scale=1.0, ammo_reward=0.1)
    with shaped_and_plain(cfg, ammo_reward=0.0) as (env, plain, _):
        ammo = env.game.get_game_variable(vzd.GameVariable.SELECTED_WEAPON_AMMO)
        assert ammo == 26
        fired, attacks = 0.0, 0
        for action, reward, plain_reward, _ in lockstep(env, plain, 300):
            left = env.game.get_game_variable(vzd.GameVariable.SELECTED_WEAPON_AMMO)
            assert reward == pytest.approx(plain_reward - 0.1 * (ammo - left))
            attacks += action == 2  # the round may leave the gun a step after its ATTACK, inside the refire
            fired += ammo - left
            ammo = left
        assert 0 < fired <= attacks, (fired, attacks)
