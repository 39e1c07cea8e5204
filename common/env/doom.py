"""A ViZDoom scenario as a gymnasium environment, with the paper's actions and preprocessing.

``cfg.scenario`` (default ``basic``) picks one of common/scenarios.py's standard scenarios; its own
``.cfg`` gives the map, the rewards and the buttons. Actions: one one-hot action per available button,
in the .cfg's order (basic: 0 move left, 1 move right, 2 shoot, the paper's 3x3 identity).
Observations: the grayscale frame with optional Gaussian pixel noise, area-resized to 85x85 uint8. The
frame comes from ``frame_source``: ``paper``, the paper's State-node frame (320x240 RGB24, the noise
added per channel, then gray by BT.601 before the resize); ``render``, the engine's GRAY8 frame at
``resolution``; ``auto`` (the default), ``paper`` when noise is asked for, else ``render``.
Rewards: ``success`` (the paper's, for basic: 1 on each step that kills a monster, else 0; on a
``goal`` or ``survive`` scenario, 1 on the step that ends the episode a success) or ``native`` (the
game's score change, scaled).

Episode ends: ``terminated`` when the game ends it (basic's kill, a death, my_way_home's vest);
``truncated`` at the time limit (``timeout_tics``: the .cfg's, or the scenario's cap) or on an engine
crash. ``info`` always carries ``success`` (the scenario's ``success_rule``: ``kill``, at least one
kill; ``goal``, the game ended the episode before the limit with the player alive; ``survive``, alive
when the limit ends it), ``tics``, ``steps``, ``score``, ``kills``, ``health`` (the HEALTH game
variable), ``dead``, ``aborted`` and ``engine_restarts``.

Two opt-in extras for the experiments (``track_objects`` and ``record_tics``; off, nothing changes):
``info["monster_bearing"]`` (degrees, + = left of the view axis) and ``info["monster_offset"]`` (map
units sideways, + = left), from the game's own object positions in the same state as the frame (basic's
one monster); and ``tic_frames``, every engine frame of the last step (``frame_skip`` of them), for
full-rate video.

An engine crash mid-episode recreates the game and ends the episode as ``aborted`` (truncated, not a
failure of the agent); ``engine_restarts`` counts them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import vizdoom as vzd
from gymnasium import spaces

from common import scenarios
from common.config import EnvConfig
from common.env.preprocess import add_pixel_noise, resize_area, rgb_to_gray

log = logging.getLogger(__name__)
_CWD_LOCK = threading.Lock()


def env_id(scenario: str) -> str:
    """The gymnasium id of ``scenario``: ``ncpdoom/Doom`` + its CamelCase name + ``-v0``."""
    return f"ncpdoom/Doom{''.join(part.capitalize() for part in scenario.split('_'))}-v0"


ENV_ID = env_id("basic")  # "ncpdoom/DoomBasic-v0"
ENV_IDS: dict[str, str] = {name: env_id(name) for name in scenarios.SCENARIOS}
SCENARIO = Path(vzd.scenarios_path) / "basic.cfg"


def one_hot_buttons(n: int) -> tuple[list[int], ...]:
    """Action i presses button i alone (the .cfg's button order)."""
    return tuple([int(i == j) for j in range(n)] for i in range(n))


BUTTONS: tuple[list[int], ...] = one_hot_buttons(3)  # basic's: MOVE_LEFT, MOVE_RIGHT, ATTACK
MONSTER = "Cacodemon"  # basic.wad's one monster (ViZDoom's object list also holds Blood, BulletPuff, ...)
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


class DoomEnv(gym.Env):
    # gym.Env declares metadata an instance attribute, so it is not a ClassVar here.
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 35}  # noqa: RUF012

    def __init__(
        self,
        cfg: EnvConfig | None = None,
        seed: int | None = None,
        render_mode: str | None = None,
        *,
        track_objects: bool = False,
        record_tics: bool = False,
    ) -> None:
        self.cfg = cfg or EnvConfig()
        try:
            self.scenario = scenarios.get(self.cfg.scenario)
            self.spec_ = scenarios.spec(self.cfg.scenario)
        except scenarios.ScenarioError as exc:
            raise EnvStartError(str(exc)) from None
        self.buttons = one_hot_buttons(self.spec_.num_actions)
        self.render_mode = render_mode
        self.track_objects = track_objects
        self.record_tics = record_tics
        self.tic_frames: list[np.ndarray] = []  # with record_tics: the clean engine frame after each tic
        self._monster: tuple[float, float] | None = None  # (bearing degrees, sideways offset)
        size = self.cfg.frame_size
        self.observation_space = spaces.Box(0, 255, shape=(size, size), dtype=np.uint8)
        self.action_space = spaces.Discrete(len(self.buttons))
        self.engine_restarts = 0
        self._seed = seed
        self._noise_rng = np.random.default_rng(seed)
        # The paper's state costs a 4x larger RGB render plus the gray conversion: only where noise needs it.
        self.paper_state = noise_spec(self.cfg)["format"] == "RGB24"
        self.noise_sigma = self.cfg.noise_sigma  # this episode's sigma (drawn per episode if a range is set)
        self._workdir = tempfile.mkdtemp(prefix="ncpdoom-vizdoom-")
        self._game: vzd.DoomGame | None = None
        self.clean_frame: np.ndarray | None = None  # the engine's frame (RGB: paper state), before noise
        self._raw: np.ndarray | None = None  # the full-size gray frame the agent sees, before the resize
        self._obs = np.zeros((size, size), dtype=np.uint8)
        self._reset_counters()
        self._start_game()

    @property
    def num_actions(self) -> int:
        """One one-hot action per button of the scenario's .cfg."""
        return len(self.buttons)

    # -- engine ---------------------------------------------------------------------------------

    def _start_game(self) -> None:
        game = vzd.DoomGame()
        try:
            game.load_config(str(self.scenario.cfg_path))
            if self.paper_state:
                game.set_screen_resolution(vzd.ScreenResolution.RES_320X240)
                game.set_screen_format(vzd.ScreenFormat.RGB24)
            else:
                game.set_screen_resolution(_RESOLUTIONS[self.cfg.resolution])
                game.set_screen_format(vzd.ScreenFormat.GRAY8)
            game.set_window_visible(False)
            game.set_sound_enabled(False)
            game.set_mode(vzd.Mode.PLAYER)
            game.set_episode_timeout(self.cfg.timeout_tics)
            game.set_objects_info_enabled(self.track_objects)
            game.set_doom_config_path(os.path.join(self._workdir, "_vizdoom.ini"))
            if self._seed is not None:
                game.set_seed(int(self._seed) % (2**31))
            with _CWD_LOCK:  # the working directory is the process's: envs restarting on threads take turns
                cwd = os.getcwd()
                os.chdir(self._workdir)  # ViZDoom writes _vizdoom/ into the working directory
                try:
                    game.init()
                finally:
                    os.chdir(cwd)
        except Exception as exc:
            raise EnvStartError(
                f"ViZDoom failed to start the {self.scenario.name} scenario ({self.scenario.cfg_path}): {exc}"
            ) from exc
        self._game = game

    def _restart_game(self, reason: BaseException, during: str) -> None:
        """Recreate the game after a crash; ``during`` says what the engine was doing, for the log."""
        self.engine_restarts += 1
        log.warning("ViZDoom engine crashed during %s (%s); restart %d", during, reason, self.engine_restarts)
        if self.engine_restarts > self.cfg.max_restarts:
            raise EnvStartError(f"ViZDoom crashed {self.engine_restarts} times; giving up") from reason
        self._close_game()
        if self._seed is not None:
            self._seed = int(self._seed) + 7919 * self.engine_restarts
        self._start_game()

    @property
    def game(self) -> vzd.DoomGame:
        """The running engine; a closed env has none."""
        if self._game is None:
            raise RuntimeError("the ViZDoom game is closed")
        return self._game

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
        self._health = 0.0
        self._ammo = 0.0
        self._dead = False
        self._finished = False
        self._timed_out = False
        self._cells: set[tuple[int, int]] = set()  # novelty_reward's squares visited this episode

    def _observe(self) -> np.ndarray:
        state = self.game.get_state()
        if state is not None:  # None once the episode is over: keep the last frame
            self.clean_frame = state.screen_buffer
            self._raw = self.view(self.clean_frame, self._noise_rng)
            self._obs = resize_area(self._raw, self.cfg.frame_size)
            if self.track_objects:
                self._monster = monster_geometry(state.objects)
        elif self.track_objects:
            self._monster = None  # the episode is over: no monster in view
        return self._obs

    def _success(self) -> bool:
        """The scenario's ``success_rule`` on the episode so far (module docstring)."""
        rule = self.scenario.success_rule
        if rule == "kill":
            return self._kills > 0
        if rule == "goal":
            return self._finished and not self._timed_out and not self._dead
        return self._finished and self._timed_out and not self._dead  # survive

    def _info(self, aborted: bool = False) -> dict[str, Any]:
        info: dict[str, Any] = {
            "success": self._success(),
            "tics": self._tics,
            "steps": self._steps,
            "score": self._score,
            "kills": self._kills,
            "health": self._health,
            "dead": self._dead,
            "aborted": aborted,
            "engine_restarts": self.engine_restarts,
        }
        if self.track_objects:
            bearing, offset = self._monster if self._monster is not None else (None, None)
            info["monster_bearing"], info["monster_offset"] = bearing, offset
        return info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._seed = seed
            self._noise_rng = np.random.default_rng(seed)
            self.game.set_seed(int(seed) % (2**31))
        for attempt in range(2):
            try:
                self.game.new_episode()
                break
            except _ENGINE_ERRORS as exc:
                if attempt:
                    raise
                self._restart_game(exc, during="new_episode")  # between episodes: none is aborted
        self._reset_counters()
        self._health = float(self.game.get_game_variable(vzd.GameVariable.HEALTH))
        self._ammo = self._selected_ammo()
        if self.cfg.novelty_reward:
            self._entered_new_cell()  # the start square is not new
        lo, hi = self.cfg.noise_sigma, self.cfg.noise_sigma_max
        self.noise_sigma = float(self._noise_rng.uniform(lo, hi)) if hi > lo else lo
        return self._observe(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not 0 <= int(action) < len(self.buttons):
            names = ", ".join(f"{i} ({b})" for i, b in enumerate(scenarios.action_names(self.cfg.scenario)))
            raise ValueError(f"action must be one of {names}, got {action!r}")
        game = self.game
        try:
            if self.record_tics:
                delta = self._advance_recording(self.buttons[int(action)])
            else:
                delta = game.make_action(self.buttons[int(action)], self.cfg.frame_skip)
            finished = game.is_episode_finished()
            kills = int(game.get_game_variable(vzd.GameVariable.KILLCOUNT))
            health = float(game.get_game_variable(vzd.GameVariable.HEALTH))
            ammo = self._selected_ammo()
            dead = bool(game.is_player_dead())
            timed_out = finished and bool(game.is_episode_timeout_reached())
            obs = self._observe()  # inside the guard: the engine may die between the action and the frame
        except _ENGINE_ERRORS as exc:
            self._restart_game(exc, during="a step")
            self._steps += 1
            return self._obs, 0.0, False, True, self._info(aborted=True)
        self._steps += 1
        # Tics are counted as frame_skip per action: the kill may land inside the last skip.
        self._tics = min(self._tics + self.cfg.frame_skip, self.cfg.timeout_tics)
        self._score += float(delta)
        killed = kills > self._kills
        health_change = health - self._health
        self._kills, self._health, self._dead = kills, health, dead
        ammo_change, self._ammo = ammo - self._ammo, ammo
        self._finished, self._timed_out = finished, timed_out
        # Ended by the game (basic's kill, a death, a goal) or by the time limit, which is truncation; on
        # basic the limit can come between the kill and the map's end of the episode: still the game's.
        terminated = finished and (dead or not timed_out or (self.scenario.ends_on_kill and kills > 0))
        truncated = finished and not terminated
        if self.cfg.reward == "success" and self.scenario.success_rule == "kill":
            reward = 1.0 if killed else 0.0
        elif self.cfg.reward == "success":  # goal, survive: 1 on the step that ends the episode a success
            reward = 1.0 if finished and self._success() else 0.0
        else:
            reward = float(delta) * self.cfg.reward_scale
        if self.cfg.health_reward:  # shaping for training only: the score stays the game's
            reward += health_change * self.cfg.health_reward
        if self.cfg.ammo_reward:  # shaping for training only, as health_reward
            reward += ammo_change * self.cfg.ammo_reward
        if self.cfg.novelty_reward and not finished and self._entered_new_cell():
            reward += self.cfg.novelty_reward  # shaping for training only, as health_reward
        return obs, reward, terminated, truncated, self._info()

    def _selected_ammo(self) -> float:
        """Rounds left for the selected weapon (0 when ammo_reward is off: the variable is not read). A
        weapon switch reads as a change too: the shaping is meant for one-weapon maps."""
        if not self.cfg.ammo_reward:
            return 0.0
        return float(self.game.get_game_variable(vzd.GameVariable.SELECTED_WEAPON_AMMO))

    def novelty_square(self) -> tuple[int, int]:
        """The map square (``novelty_cell`` map units a side) the player stands in."""
        game, side = self.game, self.cfg.novelty_cell
        x = game.get_game_variable(vzd.GameVariable.POSITION_X)
        y = game.get_game_variable(vzd.GameVariable.POSITION_Y)
        return int(x // side), int(y // side)

    def _entered_new_cell(self) -> bool:
        """Whether the player stands in a square not visited before this episode (it is now)."""
        cell = self.novelty_square()
        new = cell not in self._cells
        self._cells.add(cell)
        return new

    def _advance_recording(self, buttons: list[int]) -> float:
        """``make_action(buttons, frame_skip)`` one tic at a time, keeping every tic's frame."""
        game = self.game
        game.set_action(buttons)
        self.tic_frames = []
        delta = 0.0
        for _ in range(self.cfg.frame_skip):
            game.advance_action(1, True)
            delta += float(game.get_last_reward())
            state = game.get_state()
            if state is not None:
                self.tic_frames.append(state.screen_buffer.copy())
            if game.is_episode_finished():
                break
        return delta

    def view(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """An engine frame as the agent sees it before the resize: this episode's noise added (on the
        RGB frame in the paper state, then converted to gray), full-size gray uint8."""
        noisy = add_pixel_noise(frame, self.noise_sigma, rng)
        return rgb_to_gray(noisy) if noisy.ndim == 3 else noisy

    @property
    def noise(self) -> dict[str, Any]:
        """Where this episode's noise is added: sigma and the frame it goes on (the eval JSON's ``noise``)."""
        return {**noise_spec(self.cfg), "sigma": float(self.noise_sigma)}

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


def noise_spec(cfg: EnvConfig) -> dict[str, Any]:
    """``{"sigma", "width", "height", "format"}``: the noise ``cfg`` asks for and the frame it goes on."""
    noisy = max(cfg.noise_sigma, cfg.noise_sigma_max) > 0
    if cfg.frame_source == "paper" or (cfg.frame_source == "auto" and noisy):
        width, height, fmt = 320, 240, "RGB24"
    else:
        width, height = (int(v) for v in cfg.resolution.split("x"))
        fmt = "GRAY8"
    return {"sigma": float(cfg.noise_sigma), "width": width, "height": height, "format": fmt}


def monster_geometry(objects: Any) -> tuple[float, float] | None:
    """(bearing in degrees, + = left; sideways offset in map units, + = left) of the monster seen from
    the player, from ViZDoom's object list; None when either is missing (e.g. after the kill)."""
    player = next((o for o in objects if o.name == "DoomPlayer"), None)
    monster = next((o for o in objects if o.name == MONSTER), None)  # not its blood, puffs or corpse
    if player is None or monster is None:
        return None
    dx, dy = monster.position_x - player.position_x, monster.position_y - player.position_y
    heading = math.radians(player.angle)  # Doom angles: counter-clockwise from east, so + is left
    bearing = math.degrees(math.atan2(dy, dx)) - player.angle
    bearing = (bearing + 180.0) % 360.0 - 180.0
    offset = -dx * math.sin(heading) + dy * math.cos(heading)
    return bearing, offset


def _make(scenario: str, cfg: EnvConfig | None = None, **kwargs: Any) -> DoomEnv:
    """The entry point of a scenario's gymnasium id: ``cfg`` (default: the defaults) on ``scenario``."""
    given = {} if cfg is None else cfg.model_dump(exclude_unset=True)
    if given.get("scenario", scenario) != scenario:
        raise ValueError(f"{env_id(scenario)} runs {scenario}, but cfg.scenario is {given['scenario']!r}")
    # rebuilt, so that an unset timeout_tics is this scenario's own limit
    return DoomEnv(EnvConfig(**{**given, "scenario": scenario}), **kwargs)


for _name, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="common.env.doom:_make", kwargs={"scenario": _name})
