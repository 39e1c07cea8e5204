"""``ncpdoom bench noise``: the noise test's frame sources, the noise std each leaves at the network's
input and the env step time of each (:func:`services.bench.measures.noise_benchmark`)."""

from __future__ import annotations

import argparse

from common.config import Config
from services.bench import measures
from services.bench.shared import Result, sizes


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """The noise test's frame sources: noise std at the network's input, and the env step time."""
    round_s, rounds = sizes(args, 0.5, 5, 0.02, 1)
    result = measures.noise_benchmark(frames=20 if args.quick else 400, rounds=rounds, round_s=round_s)
    return result, measures.noise_table(result)
