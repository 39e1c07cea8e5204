"""How greedy the Boltzmann exploration really is on a checkpoint's own Q values.

Plays a few greedy episodes of the checkpoint's scenario, records Q at every step, and prints the
spread max(Q) - min(Q) per step and, for each temperature, the mean probability softmax(Q / T) gives
the best action (1 / actions is uniform); then how the greedy episodes went: the share of each
action, the longest run of one action, and the share of steps whose frame did not change (walking
into a wall). On my_way_home the spread is small (its one reward is +1, discounted over hundreds of
steps), so a temperature well above it explores as a random walk does: what its
``explore.temperature_end`` is chosen by; the figures are in docs/results/scenarios/README.md:

    .venv/bin/python docs/results/scenarios/my_way_home/q_spread.py \
        docs/results/scenarios/my_way_home/ncp-12min/latest.pt
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np

from common.agent.evaluation import ModelPolicy, play_episodes
from common.agent.exploration import boltzmann_probs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from played import checkpoint_from_args  # docs/results/scenarios/played.py

TEMPERATURES = (0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001)


def main() -> None:
    args, loaded = checkpoint_from_args(__doc__, episodes=3, seed=1)
    cfg, policy = loaded.cfg, ModelPolicy(loaded.model)
    seen: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    act = policy.act

    def act_and_record(obs: np.ndarray, info: dict) -> int:
        action = act(obs, info)
        seen.append(policy.last_q.copy())
        frames.append(obs.copy())
        return action

    policy.act = act_and_record  # type: ignore[method-assign]
    episodes = play_episodes(cfg.env, policy, args.episodes, args.seed)
    q = np.array(seen)
    spread = q.max(axis=1) - q.min(axis=1)
    print(f"{cfg.env.scenario}: {len(q)} steps, mean Q {q.mean():.3f}, spread median {np.median(spread):.4f}")
    print(f"temperature -> mean probability of the best action (uniform: {1 / q.shape[1]:.3f})")
    for t in TEMPERATURES:
        print(f"  {t:<6g} {boltzmann_probs(q, t).max(axis=1).mean():.3f}")
    actions = q.argmax(axis=1)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[-1, actions, -1])))
    unchanged = np.mean([np.array_equal(a, b) for a, b in itertools.pairwise(frames)])
    share = np.bincount(actions, minlength=q.shape[1]) / len(actions)
    print(
        f"greedy: {sum(e.success for e in episodes)}/{len(episodes)} reached the goal; action shares "
        f"{np.round(share, 2).tolist()}; longest run of one action {runs.max()} steps; "
        f"frame unchanged after {unchanged:.0%} of the steps"
    )


if __name__ == "__main__":
    main()
