"""The command line of the scripts here that play a trained checkpoint: its path, how many episodes,
the seed; the checkpoint loaded with the model its stored config names."""

from __future__ import annotations

import argparse

from services.experiments.sources import LoadedPolicy, from_checkpoint


def checkpoint_from_args(
    doc: str, episodes: int, seed: int, scenario: str | None = None
) -> tuple[argparse.Namespace, LoadedPolicy]:
    """Parse ``checkpoint [--episodes N] [--seed S]`` (``doc``'s first line is the help) and load the
    checkpoint; a usage error if it was trained on another scenario than ``scenario`` (any if None)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--seed", type=int, default=seed)
    args = parser.parse_args()
    loaded = from_checkpoint(args.checkpoint)
    if scenario is not None and loaded.cfg.env.scenario != scenario:
        parser.error(f"{args.checkpoint} was trained on {loaded.cfg.env.scenario}, not {scenario}")
    return args, loaded
