"""The random policy on ViZDoom's standard scenarios, measured: the baseline of the scenario results.

For each scenario it loads ViZDoom's own ``.cfg`` (its buttons, episode limit, rewards), plays
``--episodes`` episodes choosing one available button uniformly at random per action (one-hot, as the
paper does for basic) with frame skip 4 on a 160x120 gray render, and writes each scenario's buttons,
limits and the random policy's score, episode length in actions, kills and deaths. Seeded: ViZDoom
and numpy both.

    .venv/bin/python docs/results/scenarios/random_policy.py --json docs/results/scenarios/random-policy.json

``--frame-skip`` and ``--scenario`` measure one scenario at another frame skip (my_way_home at 8).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import vizdoom as vzd

SCENARIOS = (
    "basic",
    "defend_the_center",
    "defend_the_line",
    "health_gathering",
    "health_gathering_supreme",
    "take_cover",
    "my_way_home",
    "deadly_corridor",
    "predict_position",
)


def measure(name: str, episodes: int, frame_skip: int, seed: int) -> dict[str, Any]:
    game = vzd.DoomGame()
    game.load_config(os.path.join(vzd.scenarios_path, f"{name}.cfg"))
    game.set_window_visible(False)
    game.set_sound_enabled(False)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_screen_format(vzd.ScreenFormat.GRAY8)
    game.set_seed(seed)
    game.init()
    try:
        buttons = [b.name for b in game.get_available_buttons()]
        rng = np.random.default_rng(seed)
        scores, steps, kills, deaths = [], [], [], 0
        start = time.monotonic()
        for _ in range(episodes):
            game.new_episode()
            n = 0
            while not game.is_episode_finished():
                n += 1
                action = [0] * len(buttons)
                action[int(rng.integers(len(buttons)))] = 1
                game.make_action(action, frame_skip)
            scores.append(game.get_total_reward())
            steps.append(n)  # actions (frame_skip tics each; ViZDoom's episode time is 0 on some maps)
            kills.append(game.get_game_variable(vzd.GameVariable.KILLCOUNT))
            deaths += int(game.is_player_dead())
        return {
            "buttons": buttons,
            "episode_timeout_tics": game.get_episode_timeout(),
            "living_reward": game.get_living_reward(),
            "death_penalty": game.get_death_penalty(),
            "episodes": episodes,
            "mean_score": float(np.mean(scores)),
            "std_score": float(np.std(scores, ddof=1)),
            "mean_steps": float(np.mean(steps)),
            "mean_kills": float(np.mean(kills)),
            "deaths": deaths,
            "seconds": round(time.monotonic() - start, 1),
        }
    finally:
        game.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--frame-skip", type=int, default=4)
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--scenario", action="append", choices=SCENARIOS, help="only this one (repeatable)")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT")
    args = parser.parse_args()
    results = {"frame_skip": args.frame_skip, "seed": args.seed, "vizdoom": vzd.__version__, "scenarios": {}}
    for name in args.scenario or SCENARIOS:
        r = measure(name, args.episodes, args.frame_skip, args.seed)
        results["scenarios"][name] = r
        print(
            f"{name:26s} {len(r['buttons'])} buttons  limit {r['episode_timeout_tics']:5d} tics  "
            f"score {r['mean_score']:9.2f} ± {r['std_score']:7.2f}  {r['mean_steps']:6.1f} steps  "
            f"kills {r['mean_kills']:5.2f}  deaths {r['deaths']}/{r['episodes']}",
            flush=True,
        )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
