"""The replay file a learner writes at a graceful stop (``replay.save_on_stop``): its size at the default
config and how long it takes to write and to read back, full. Run from the checkout:

    .venv/bin/python docs/perf/replay_save.py --json docs/perf/replay-save.json

The replay (the default config's sizes and model, every slot filled with seeded random frames) is saved
into a temporary directory under ``--dir`` (default: runs/, on the disk a run directory lives on), then
loaded into a second replay, ``--rounds`` times; the figures are the medians. The file is the size of the
replay's arrays (its ``nbytes``) less the sum tree, which is rebuilt at load, plus a small header.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.agent.models import build_model  # noqa: E402
from common.config import Config  # noqa: E402
from common.learning.replay import SequenceReplay  # noqa: E402


def default_replay(cfg: Config) -> SequenceReplay:
    state_size = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions).state_size
    return SequenceReplay.from_config(
        cfg.replay, cfg.env.frame_size, state_size, 0, num_actions=cfg.env.num_actions
    )


def measure(directory: Path, rounds: int) -> dict[str, Any]:
    cfg = Config()
    replay = default_replay(cfg)
    rng = np.random.default_rng(0)
    n = replay.capacity
    replay.obs[:] = rng.integers(0, 256, replay.obs.shape, dtype=np.uint8)
    replay.actions[:] = rng.integers(0, cfg.env.num_actions, replay.actions.shape, dtype=np.uint8)
    replay.rewards[:] = rng.normal(0, 1, replay.rewards.shape).astype(np.float32)
    replay.mask[:] = True
    replay.priority[:] = rng.random(n) + 0.1
    replay.size, replay.pos, replay.added = n, 0, n
    target = default_replay(cfg)
    saves, loads, written = [], [], 0
    with tempfile.TemporaryDirectory(dir=directory, prefix="replay-save-") as tmp:
        path = Path(tmp) / "replay.bin"
        for _ in range(rounds):
            t = time.perf_counter()
            written = replay.save(path, tag="measure")
            saves.append(time.perf_counter() - t)
            t = time.perf_counter()
            assert target.load(path, tag="measure") == n
            loads.append(time.perf_counter() - t)
            assert np.array_equal(target.obs, replay.obs)
    return {
        "config": {
            "model": cfg.model.name,
            "capacity": cfg.replay.capacity,
            "seq_len": cfg.replay.seq_len,
            "frame_size": cfg.env.frame_size,
            "state_size": replay.state_size,
        },
        "replay_nbytes": replay.nbytes,
        "file_bytes": written,
        "save_s": statistics.median(saves),
        "load_s": statistics.median(loads),
        "rounds": rounds,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "load_1min": os.getloadavg()[0],
            "python": platform.python_version(),
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dir", type=Path, default=ROOT / "runs", help="where the temporary file is written")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    args.dir.mkdir(parents=True, exist_ok=True)
    out = measure(args.dir, args.rounds)
    text = json.dumps(out, indent=2) + "\n"
    if args.json is not None:
        args.json.write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
