"""How a defend_the_center checkpoint spends its 26 rounds.

Plays greedy episodes of the checkpoint (seeded as the paper protocol's first test, 12345) and prints,
per episode, the kills, the rounds left at the end, and how often each action was chosen, then the
means. A kill takes one round, so kills per round fired is the agent's aim: what defend_the_center's
``env.ammo_reward`` (a price on each round fired) is chosen by; the figures are in
docs/results/scenarios/README.md:

    .venv/bin/python docs/results/scenarios/defend_the_center/rounds.py \
        docs/results/scenarios/defend_the_center/ncp-30min-seed-1/latest.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import vizdoom as vzd

from common.agent.evaluation import ModelPolicy
from common.env.doom import DoomEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from played import checkpoint_from_args  # docs/results/scenarios/played.py


def main() -> None:
    args, loaded = checkpoint_from_args(__doc__, episodes=10, seed=12345, scenario="defend_the_center")
    env = DoomEnv(loaded.cfg.env, seed=args.seed)
    policy = ModelPolicy(loaded.model)
    names = [b.name for b in env.game.get_available_buttons()]
    rows = []
    try:
        for episode in range(args.episodes):
            obs, info = env.reset()
            policy.reset()
            counts = np.zeros(len(names), dtype=int)
            done = False
            while not done:
                action = policy.act(obs, info)
                counts[action] += 1
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            left = env.game.get_game_variable(vzd.GameVariable.SELECTED_WEAPON_AMMO)
            rows.append([info["kills"], left, info["steps"], *counts])
            chosen = "  ".join(f"{n} {c:3d}" for n, c in zip(names, counts, strict=True))
            row = f"kills {info['kills']:2d}  rounds left {left:2.0f}  steps {info['steps']:3d}"
            print(f"episode {episode}: {row}  {chosen}")
    finally:
        env.close()
    table = np.array(rows, dtype=float)
    kills, left, steps = table[:, :3].mean(axis=0)
    empty = int((table[:, 1] == 0).sum())
    print(
        f"mean over {len(rows)}: kills {kills:.1f}, rounds left {left:.1f}, steps {steps:.1f}; "
        f"every round fired in {empty}/{len(rows)} episodes"
    )


if __name__ == "__main__":
    main()
