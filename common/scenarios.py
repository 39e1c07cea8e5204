"""ViZDoom's standard scenarios: what each one is, read from its own ``.cfg``, plus how it is judged.

The buttons, the episode limit and the rewards come from the scenario's ``.cfg`` in the ViZDoom
install (read with ``DoomGame.load_config``, no engine started); every button becomes one one-hot
discrete action, as the paper does for basic. What counts as success and the target score are the
product's own choices, each with its source. The ``scoring`` texts follow ViZDoom's description of
its default scenarios; the random policy's figures confirm them where they can (defend_the_center and
defend_the_line score kills minus deaths; health_gathering and take_cover one point per tic alive, less
100 for dying on health_gathering). ``random_score`` is the random policy measured by
docs/results/scenarios/random_policy.py (100 seeded episodes, frame skip 4).

``success_rule`` is the machine form of ``success``, applied by common/env/doom.py to every episode:

- ``kill``: at least one kill (``KILLCOUNT > 0``): basic, predict_position (their maps end on the kill),
  defend_the_center and defend_the_line (they end on the player's death or the limit).
- ``goal``: the game ended the episode before the limit with the player alive: my_way_home and
  deadly_corridor, whose maps end the episode when the player reaches the vest.
- ``survive``: the player is alive when the episode limit ends it: health_gathering(_supreme) and
  take_cover.

``settings`` are config values (dotted keys, e.g. ``{"env.timeout_tics": 2100}``) that the scenario
needs: common/config.py applies them as a layer above the built-in defaults and below the config file,
the ``NCPDOOM__`` variables and ``--set`` (``ncpdoom config show`` names them ``scenario NAME``). Only
what is needed to run is filled here: an episode cap where the .cfg sets no limit (take_cover,
defend_the_line: 2,100 tics, 60 s, the limit health_gathering and defend_the_center set in their own
.cfg; a random policy dies well before it, so it binds only on a good agent and keeps the paper's
5 x 30 evaluation episodes bounded). Learning settings (reward scale, gamma, n-step, sequence length)
go in the same mapping, chosen by measurement.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Literal

SuccessRule = Literal["kill", "goal", "survive"]
SUCCESS_RULES: tuple[str, ...] = ("kill", "goal", "survive")


class ScenarioError(ValueError):
    """A scenario that is unknown, missing from the ViZDoom install, or has buttons we cannot map."""


@dataclass(frozen=True)
class Scenario:
    name: str
    scoring: str  # how the .cfg's rewards add up to the score
    success: str  # what counts as a successful episode
    target: float  # the evaluation mean score a trained agent should reach
    target_source: str
    random_score: float  # mean score of the random policy (docs/results/scenarios/random-policy.json)
    success_rule: SuccessRule = "kill"  # the machine form of ``success`` (module docstring)
    # the map ends the episode a few tics after the kill: a kill in the last tics before the limit,
    # which then ends the episode first, still ends it as the game's (terminated, not truncated)
    ends_on_kill: bool = False
    # config values the scenario needs (dotted keys), a layer between the defaults and the config file
    settings: Mapping[str, object] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def cfg_path(self) -> Path:
        import vizdoom as vzd  # here, not at the top: the registry's names and settings need no engine

        return Path(vzd.scenarios_path) / f"{self.name}.cfg"


@dataclass(frozen=True)
class ScenarioSpec:
    """What the scenario's ``.cfg`` declares."""

    buttons: tuple[str, ...]
    episode_timeout_tics: int  # 0: no limit
    living_reward: float
    death_penalty: float
    game_variables: tuple[str, ...]

    @property
    def num_actions(self) -> int:
        return len(self.buttons)


# Learning settings for the long-episode scenarios (episodes of hundreds of steps against basic's tens):
# a longer discount horizon and n-step return, and half the default replay ratio so that the actors bring
# twice the fresh experience per update. Measured on defend_the_center against the defaults
# (docs/results/scenarios/README.md); the other scenarios take them unmeasured.
_LONG_EPISODES = {"learn.gamma": 0.99, "learn.n_step": 5, "learn.replay_ratio": 2.0}
# Scores counted in kills (+1 each, -1 for dying): unscaled.
_KILLS = MappingProxyType({**_LONG_EPISODES, "env.reward_scale": 1.0})
# defend_the_center gives 26 rounds and a kill takes one. Without a price on a round an agent can learn
# to fire at anything and spend them all; 0.3 a round (training only) is the price, of those measured,
# under which every seed reaches the goal (docs/results/scenarios/README.md). defend_the_line is
# unmeasured.
_AIMED_KILLS = MappingProxyType({**_KILLS, "env.ammo_reward": 0.3})
# Scores counted in tics alive (+1 per tic, 4 per step at frame skip 4, -100 for dying): basic's 0.01,
# and health shaping: on health_gathering the living reward alone taught little beyond random
# (docs/results/scenarios/README.md), because every step pays the same until the death.
_SURVIVAL = MappingProxyType({**_LONG_EPISODES, "env.reward_scale": 0.01, "env.health_reward": 0.01})
# Scores of one point for the goal (my_way_home's vest): unscaled, or the one reward is 0.01. Its
# Q-values differ little between actions (docs/results/scenarios/my_way_home/q_spread.py), so the
# default end temperature explores as a random walk does; a tenth of it finds the vest more often.
# Frame skip 8 halves the decisions from the farthest spawn to the vest, and only with it did the agent
# rise above random's level. It learns late and not reliably (docs/results/scenarios/README.md).
_GOAL = MappingProxyType(
    {**_LONG_EPISODES, "env.reward_scale": 1.0, "explore.temperature_end": 0.005, "env.frame_skip": 8}
)

# basic's learning rate and replay ratio, chosen with `bench solve --models ncp --seeds 5 --first-seed 100`
# (training seeds 100-104; docs/perf/tune/*.json) and reported on seeds 0-4 (docs/perf/solve.json): the
# fastest median time to the stop among the settings whose stopped checkpoints scored at least 70 on
# average (the table in docs/performance.md).
_BASIC = MappingProxyType({"learn.lr": 2e-3, "learn.replay_ratio": 6.0})

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "basic",
            "+101 for the kill, -5 per missed shot, -1 per tic",
            "the monster is killed before the limit",
            70.0,
            "this project's solve threshold (`ncpdoom up --until-score 70`)",
            -131.9,
            ends_on_kill=True,
            settings=_BASIC,
        ),
        Scenario(
            "defend_the_center",
            "+1 per kill, -1 for dying",
            "more than 0 kills",
            10.0,
            "this project's goal (Sample Factory 2.0's APPO model card, huggingface.co/edbeeching/"
            "doom_defend_the_center_3333, self-reports a mean reward of 24.00 +/- 1.41)",
            0.35,
            settings=_AIMED_KILLS,
        ),
        Scenario(
            "defend_the_line",
            "+1 per kill, -1 for dying",
            "more than 0 kills",
            10.0,
            "this project: clearly above random",
            6.85,
            settings=MappingProxyType({**_KILLS, "env.timeout_tics": 2100}),
        ),
        Scenario(
            "health_gathering",
            "+1 per tic alive, -100 for dying",
            "alive at the 2,100-tic limit",
            1000.0,
            "this project's goal",
            404.6,
            success_rule="survive",
            settings=_SURVIVAL,
        ),
        Scenario(
            "health_gathering_supreme",
            "+1 per tic alive, -100 for dying",
            "alive at the 2,100-tic limit",
            1000.0,
            "this project: health_gathering's goal",
            318.9,
            success_rule="survive",
            settings=_SURVIVAL,
        ),
        Scenario(
            "take_cover",
            "+1 per tic alive",
            "alive at the 2,100-tic cap (its .cfg sets no limit)",
            1000.0,
            "this project: clearly above random",
            333.5,
            success_rule="survive",
            settings=MappingProxyType({**_SURVIVAL, "env.timeout_tics": 2100}),
        ),
        Scenario(
            "my_way_home",
            "+1 for reaching the vest, -0.0001 per tic",
            "the vest is reached before the limit",
            0.5,
            "this project: the vest in most episodes",
            -0.13,
            success_rule="goal",
            settings=_GOAL,
        ),
        Scenario(
            "deadly_corridor",
            "+dX toward the vest, -dX away, -100 for dying",
            "the vest is reached",
            0.0,
            "this project: above random",
            -82.8,
            success_rule="goal",
            settings=MappingProxyType(_LONG_EPISODES),
        ),
        Scenario(
            "predict_position",
            "+1 for the kill, -0.001 per tic",
            "the monster is killed",
            0.5,
            "this project: the kill in most episodes",
            0.01,
            settings=MappingProxyType({"env.reward_scale": 1.0}),  # +1 for the kill: unscaled
            ends_on_kill=True,
        ),
    )
}


def get(name: str) -> Scenario:
    """The scenario called ``name``; ScenarioError naming the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


@functools.cache
def spec(name: str) -> ScenarioSpec:
    """Read ``name``'s .cfg from the ViZDoom install; ScenarioError if it is missing or not mappable."""
    scenario = get(name)
    import vizdoom as vzd

    if not scenario.cfg_path.is_file():
        raise ScenarioError(f"scenario {name}: {scenario.cfg_path} is not in the ViZDoom install")
    game = vzd.DoomGame()
    try:
        game.load_config(str(scenario.cfg_path))
    except Exception as exc:
        raise ScenarioError(f"scenario {name}: ViZDoom cannot read {scenario.cfg_path}: {exc}") from exc
    buttons = game.get_available_buttons()
    delta = [b.name for b in buttons if vzd.is_delta_button(b)]
    if delta:
        raise ScenarioError(f"scenario {name}: delta buttons {', '.join(delta)} cannot be one-hot actions")
    if not buttons:
        raise ScenarioError(f"scenario {name}: its .cfg declares no buttons")
    return ScenarioSpec(
        buttons=tuple(b.name for b in buttons),
        episode_timeout_tics=int(game.get_episode_timeout()),
        living_reward=float(game.get_living_reward()),
        death_penalty=float(game.get_death_penalty()),
        game_variables=tuple(v.name for v in game.get_available_game_variables()),
    )


def action_names(name: str) -> tuple[str, ...]:
    """The scenario's actions by name, in its .cfg's order: its buttons in lower case."""
    return tuple(b.lower() for b in spec(name).buttons)


def table() -> list[list[str]]:
    """One row per scenario, for ``ncpdoom scenarios``."""
    rows = []
    for s in SCENARIOS.values():
        sp = spec(s.name)
        cap = s.settings.get("env.timeout_tics")
        limit = f"{sp.episode_timeout_tics} tics" if sp.episode_timeout_tics else f"none (cap {cap} tics)"
        rows.append(
            [
                s.name,
                ", ".join(sp.buttons),
                limit,
                s.scoring,
                s.success,
                f"{s.target:g}",
                f"{s.random_score:g}",
            ]
        )
    return rows
