"""How much of my_way_home's map a random walk covers, in the squares of ``env.novelty_reward``.

Plays 40 episodes choosing one of the scenario's 5 buttons uniformly per action (frame skip 4, seeded)
and counts, per square size, the squares entered in each episode and in all of them, and the episodes
that reached the vest. It sized the novelty bonus tried in docs/results/scenarios/README.md:

    .venv/bin/python docs/results/scenarios/my_way_home/random_coverage.py
"""

from __future__ import annotations

import os

import numpy as np
import vizdoom as vzd

EPISODES, SIDES = 40, (32, 64, 128)


def main() -> None:
    game = vzd.DoomGame()
    game.load_config(os.path.join(vzd.scenarios_path, "my_way_home.cfg"))
    game.set_window_visible(False)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_seed(1)
    game.init()
    buttons = len(game.get_available_buttons())
    rng = np.random.default_rng(0)
    everywhere: dict[int, set[tuple[int, int]]] = {side: set() for side in SIDES}
    per_episode: dict[int, list[int]] = {side: [] for side in SIDES}
    vests = 0
    try:
        for _ in range(EPISODES):
            game.new_episode()
            seen: dict[int, set[tuple[int, int]]] = {side: set() for side in SIDES}
            while not game.is_episode_finished():
                x = game.get_game_variable(vzd.GameVariable.POSITION_X)
                y = game.get_game_variable(vzd.GameVariable.POSITION_Y)
                for side in SIDES:
                    seen[side].add((int(x // side), int(y // side)))
                action = [0] * buttons
                action[rng.integers(buttons)] = 1
                game.make_action(action, 4)
            vests += game.get_total_reward() > 0
            for side in SIDES:
                per_episode[side].append(len(seen[side]))
                everywhere[side] |= seen[side]
    finally:
        game.close()
    print(f"random walk, {EPISODES} episodes: the vest in {vests}")
    for side in SIDES:
        counts = per_episode[side]
        print(
            f"squares of {side} map units: {np.mean(counts):.1f} an episode (max {max(counts)}), "
            f"{len(everywhere[side])} in all"
        )


if __name__ == "__main__":
    main()
