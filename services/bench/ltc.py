"""``ncpdoom bench ltc``: the fast LTC layer against ncps's, on inference and training batches, with
the largest output difference between them (:func:`services.bench.measures.ltc_benchmark`)."""

from __future__ import annotations

import argparse

from common.config import Config
from services.bench import measures
from services.bench.shared import Result, sizes


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Both LTC implementations in alternating rounds, inference batch sizes and training sequences."""
    round_s, rounds = sizes(args, 0.4, 7, 0.02, 1)
    result = measures.ltc_benchmark(
        cfg,
        inference_batches=(1, 16) if args.quick else (1, 2, 4, 8, 16),
        train_batch=4 if args.quick else 32,
        seq_lens=[3] if args.quick else [cfg.replay.seq_len + 1, 16],
        rounds=rounds,
        round_s=round_s,
    )
    return result, measures.ltc_table(result)
