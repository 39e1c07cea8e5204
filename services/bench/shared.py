"""What the benchmarks share: the result type, sizes, config tweaks, a router, runs of ``ncpdoom up``
and the progress bar.

Every child is exec'd (``python -m services.<role>``, through :mod:`services.procs`) or started with
multiprocessing's spawn, never forked with a live Zenoh session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

from common.config import Config, NetConfig
from services import procs
from services.bus import free_tcp_endpoint

Result = tuple[dict[str, Any], str]  # the JSON result and the table printed for it
T = TypeVar("T")
STOP_S = 15.0  # how long a stopped benchmark child gets before SIGKILL


def sizes(
    args: argparse.Namespace, seconds: float, rounds: int, quick_s: float, quick_r: int
) -> tuple[float, int]:
    """``(seconds, rounds)``: the defaults or the ``--quick`` ones, unless ``--seconds``/``--rounds``."""
    if args.quick:
        seconds, rounds = quick_s, quick_r
    return (args.seconds if args.seconds is not None else seconds, args.rounds or rounds)


def net(endpoint: str, run: str) -> NetConfig:
    """A client of the benchmark's own router, in its own run (no other run's traffic)."""
    return NetConfig(run=run, connect=[endpoint], connect_timeout_s=20.0)


def with_fields(cfg: Config, **sections: dict[str, Any]) -> Config:
    """``cfg`` with some fields of some sections replaced (validated)."""
    data = cfg.to_dict()
    for section, fields in sections.items():
        data[section].update(fields)
    return Config.model_validate(data)


def progress(items: Iterable[T], desc: str, unit: str) -> Iterator[T]:
    """``items`` with a progress bar on stderr, only on a terminal (tqdm's ``disable=None``). The bar
    moves when the next item is taken, so between the measured phases, never inside one."""
    return iter(tqdm(items, desc=desc, unit=unit, disable=None, file=sys.stderr, dynamic_ncols=True))


@contextlib.contextmanager
def router(endpoint: str) -> Iterator[subprocess.Popen]:
    """A router process on ``endpoint`` for the duration of the block."""
    proc = procs.start([sys.executable, "-m", "services.router", "--listen", endpoint])
    try:
        yield proc
    finally:
        procs.stop(proc, STOP_S, name="router")


def run_up(
    cfg: Config,
    run_dir: Path,
    actors: int,
    max_minutes: float,
    extra: list[str],
    poll: Callable[[dict], None],
    final: bool = False,
) -> tuple[int, float]:
    """Run ``ncpdoom up`` as a child process; ``poll`` sees summary.json about once a second (and, with
    ``final``, once more after ``up`` has stopped). Returns its exit status and wall time."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "bench-config.json"
    cfg.save(cfg_path)
    argv = [
        sys.executable,
        "-m",
        "services.up",
        "--config",
        str(cfg_path),
        "--actors",
        str(actors),
        "--max-minutes",
        str(max_minutes),
        "--run-dir",
        str(run_dir),
        "--router",
        free_tcp_endpoint(),
        "--print-every",
        "1e9",
        *extra,
    ]
    t0 = time.monotonic()
    proc = procs.start(argv, run_dir / "bench-up.log")
    try:
        summary = run_dir / "summary.json"
        while proc.poll() is None:
            time.sleep(1.0)
            with contextlib.suppress(OSError, ValueError):
                poll(json.loads(summary.read_text()))
    finally:
        code = procs.stop(proc, timeout_s=60.0, name="up")
    wall = time.monotonic() - t0
    if final:
        with contextlib.suppress(OSError, ValueError):
            poll(json.loads((run_dir / "summary.json").read_text()))  # the monitor's last word
    return code, wall
