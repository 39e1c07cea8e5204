"""The ViZDoom "basic" scenario as a gymnasium environment, with the paper's actions and preprocessing.

Actions: 0 move left, 1 move right, 2 shoot (the paper's 3x3 identity). Observations: the grayscale
frame with optional Gaussian pixel noise, area-resized to 85x85 uint8. Rewards: ``success`` (1 on the
step that kills the monster, else 0; the paper) or ``native`` (the game's score change, scaled).
``info`` always carries ``success``, ``tics``, ``steps``, ``score``, ``kills`` and ``aborted``.

An engine crash mid-episode recreates the game and ends the episode as ``aborted`` (truncated, not a
failure of the agent); ``engine_restarts`` counts them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import vizdoom as vzd
from gymnasium import spaces

from common.config import EnvConfig
from common.preprocess import add_pixel_noise, resize_area

log = logging.getLogger(__name__)

ENV_ID = "ncpdoom/DoomBasic-v0"
SCENARIO = Path(vzd.scenarios_path) / "basic.cfg"
# Button order in basic.cfg is MOVE_LEFT, MOVE_RIGHT, ATTACK: action i presses button i alone.
BUTTONS: tuple[list[int], ...] = ([1, 0, 0], [0, 1, 0], [0, 0, 1])
_RESOLUTIONS = {
    "160x120": vzd.ScreenResolution.RES_160X120,
    "320x240": vzd.ScreenResolution.RES_320X240,
    "640x480": vzd.ScreenResolution.RES_640X480,
}
_ENGINE_ERRORS: tuple[type[BaseException], ...] = (
    vzd.ViZDoomUnexpectedExitException,
    vzd.ViZDoomErrorException,
    vzd.ViZDoomIsNotRunningException,
)


class EnvStartError(RuntimeError):
    """ViZDoom could not be started."""


class DoomBasicEnv(gym.Env):
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 35}

    def __init__(
        self, cfg: EnvConfig | None = None, seed: int | None = None, render_mode: str | None = None
    ) -> None:
        self.cfg = cfg or EnvConfig()
        self.render_mode = render_mode
        size = self.cfg.frame_size
        self.observation_space = spaces.Box(0, 255, shape=(size, size), dtype=np.uint8)
        self.action_space = spaces.Discrete(len(BUTTONS))
        self.engine_restarts = 0
        self._seed = seed
        self._noise_rng = np.random.default_rng(seed)
        self._workdir = tempfile.mkdtemp(prefix="ncpdoom-vizdoom-")
        self._game: vzd.DoomGame | None = None
        self.clean_frame: np.ndarray | None = None  # the engine's frame, before noise
        self._raw: np.ndarray | None = None  # the frame the agent sees, before the resize
        self._obs = np.zeros((size, size), dtype=np.uint8)
        self._reset_counters()
        self._start_game()

    # -- engine ---------------------------------------------------------------------------------

    def _start_game(self) -> None:
        game = vzd.DoomGame()
        try:
            game.load_config(str(SCENARIO))
            game.set_screen_resolution(_RESOLUTIONS[self.cfg.resolution])
            game.set_screen_format(vzd.ScreenFormat.GRAY8)
            game.set_window_visible(False)
            game.set_sound_enabled(False)
            game.set_mode(vzd.Mode.PLAYER)
            game.set_episode_timeout(self.cfg.timeout_tics)
            game.set_doom_config_path(os.path.join(self._workdir, "_vizdoom.ini"))
            if self._seed is not None:
                game.set_seed(int(self._seed) % (2**31))
            cwd = os.getcwd()
            os.chdir(self._workdir)  # ViZDoom writes _vizdoom/ into the working directory
            try:
                game.init()
            finally:
                os.chdir(cwd)
        except Exception as exc:
            raise EnvStartError(f"ViZDoom failed to start the basic scenario ({SCENARIO}): {exc}") from exc
        self._game = game

    def _restart_game(self, reason: BaseException) -> None:
        self.engine_restarts += 1
        log.warning("ViZDoom engine crashed (%s); restart %d", reason, self.engine_restarts)
        if self.engine_restarts > self.cfg.max_restarts:
            raise EnvStartError(f"ViZDoom crashed {self.engine_restarts} times; giving up") from reason
        self._close_game()
        if self._seed is not None:
            self._seed = int(self._seed) + 7919 * self.engine_restarts
        self._start_game()

    def _close_game(self) -> None:
        if self._game is not None:
            with contextlib.suppress(Exception):  # a crashed engine may refuse to close cleanly
                self._game.close()
            self._game = None

    # -- gymnasium API --------------------------------------------------------------------------

    def _reset_counters(self) -> None:
        self._steps = 0
        self._tics = 0
        self._kills = 0
        self._score = 0.0

    def _observe(self) -> np.ndarray:
        state = self._game.get_state()
        if state is not None:  # None once the episode is over: keep the last frame
            self.clean_frame = state.screen_buffer
            self._raw = add_pixel_noise(self.clean_frame, self.cfg.noise_sigma, self._noise_rng)
            self._obs = resize_area(self._raw, self.cfg.frame_size)
        return self._obs

    def _info(self, aborted: bool = False) -> dict[str, Any]:
        return {
            "success": self._kills > 0,
            "tics": self._tics,
            "steps": self._steps,
            "score": self._score,
            "kills": self._kills,
            "aborted": aborted,
            "engine_restarts": self.engine_restarts,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed = seed
            self._noise_rng = np.random.default_rng(seed)
            self._game.set_seed(int(seed) % (2**31))
        for attempt in range(2):
            try:
                self._game.new_episode()
                break
            except _ENGINE_ERRORS as exc:
                if attempt:
                    raise
                self._restart_game(exc)
        self._reset_counters()
        return self._observe(), self._info()

    def step(self, action: int):
        if not 0 <= int(action) < len(BUTTONS):
            raise ValueError(f"action must be 0 (left), 1 (right) or 2 (shoot), got {action!r}")
        game = self._game
        try:
            delta = game.make_action(BUTTONS[int(action)], self.cfg.frame_skip)
            finished = game.is_episode_finished()
            kills = int(game.get_game_variable(vzd.GameVariable.KILLCOUNT))
        except _ENGINE_ERRORS as exc:
            self._restart_game(exc)
            self._steps += 1
            return self._obs, 0.0, False, True, self._info(aborted=True)
        self._steps += 1
        # Tics are counted as frame_skip per action: the kill may land inside the last skip.
        self._tics = min(self._tics + self.cfg.frame_skip, self.cfg.timeout_tics)
        self._score += float(delta)
        killed = kills > self._kills
        self._kills = kills
        # The basic map ends on the kill; any other end of an episode is the time limit.
        terminated = finished and kills > 0
        truncated = finished and kills == 0
        if self.cfg.reward == "success":
            reward = 1.0 if killed else 0.0
        else:
            reward = float(delta) * self.cfg.reward_scale
        return self._observe(), reward, terminated, truncated, self._info()

    @property
    def raw_frame(self) -> np.ndarray | None:
        """The latest full-resolution grayscale frame, noise included."""
        return self._raw

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._raw is None:
            return None
        return np.repeat(self._raw[..., None], 3, axis=-1)

    def close(self) -> None:
        self._close_game()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self._close_game()


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="common.env:DoomBasicEnv")
