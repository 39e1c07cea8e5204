"""What the benchmarks share: the result type, sizes, config tweaks, a router, runs of ``ncpdoom up``
and the progress bar.

Every child is exec'd (``python -m services.<role>``, through :mod:`services.procs`) or started with
multiprocessing's spawn, never forked with a live Zenoh session.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

from common.config import Config, NetConfig
from services import procs
from services.bus import free_tcp_endpoint

Result = tuple[dict[str, Any], str]  # the JSON result and the table printed for it
T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[2]
STOP_S = 15.0  # how long a stopped benchmark child gets before SIGKILL


def sizes(
    args: argparse.Namespace, seconds: float, rounds: int, quick_s: float, quick_r: int
) -> tuple[float, int]:
    """``(seconds, rounds)``: the defaults or the ``--quick`` ones, unless ``--seconds``/``--rounds``."""
    if args.quick:
        seconds, rounds = quick_s, quick_r
    return (args.seconds if args.seconds is not None else seconds, args.rounds or rounds)


@contextlib.contextmanager
def baseline_tree(rev: str) -> Iterator[Path]:
    """This repository's ``common/`` and ``services/`` at ``rev``, in a temporary folder."""
    archive = subprocess.run(
        ["git", "archive", "--format=tar", rev, "common", "services"], cwd=ROOT, capture_output=True
    )
    if archive.returncode != 0:
        message = archive.stderr.decode(errors="replace").strip()
        raise SystemExit(f"ncpdoom bench: cannot read the baseline {rev!r} from git: {message}")
    with tempfile.TemporaryDirectory(prefix=f"ncpdoom-baseline-{rev}-") as tmp:
        with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
            tar.extractall(tmp, filter="data")
        yield Path(tmp)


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


@dataclass
class UpRun:
    """One ``ncpdoom up`` child: its exit status, its wall time and when its log first showed ``marker``
    (seconds from the start, or None)."""

    code: int
    wall_s: float
    marked_s: float | None = None


def run_up(
    cfg: Config | Path,
    run_dir: Path,
    actors: int,
    max_minutes: float,
    extra: list[str],
    poll: Callable[[dict], None],
    final: bool = False,
    tree: Path | None = None,
    marker: str | None = None,
) -> UpRun:
    """Run ``ncpdoom up`` as a child process; ``poll`` sees summary.json about once a second (and, with
    ``final``, once more after ``up`` has stopped). ``cfg``: a config, saved into the run directory, or
    a config file to pass on as it is. ``tree``: run the ``up`` of that source tree (its own imports)
    instead of this one's. ``marker``: a line of ``up``'s output to time (checked twice a second)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    if isinstance(cfg, Path):
        cfg_path = cfg
    else:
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
    env = None if tree is None else {**os.environ, "PYTHONPATH": str(tree)}
    log_path = run_dir / "bench-up.log"
    t0 = time.monotonic()
    proc = procs.start(argv, log_path, cwd=tree, env=env)
    marked: float | None = None
    last_poll = 0.0
    try:
        summary = run_dir / "summary.json"
        while proc.poll() is None:
            time.sleep(0.5)
            now = time.monotonic()
            if marker is not None and marked is None:
                with contextlib.suppress(OSError):
                    if marker in log_path.read_text(errors="replace"):
                        marked = now - t0
            if now - last_poll >= 1.0:
                last_poll = now
                with contextlib.suppress(OSError, ValueError):
                    poll(json.loads(summary.read_text()))
    finally:
        code = procs.stop(proc, timeout_s=60.0, name="up")
    wall = time.monotonic() - t0
    if final:
        with contextlib.suppress(OSError, ValueError):
            poll(json.loads((run_dir / "summary.json").read_text()))  # the monitor's last word
    if marker is not None and marked is None:
        with contextlib.suppress(OSError):
            if marker in log_path.read_text(errors="replace"):
                marked = wall  # it came in the last half second
    return UpRun(code, wall, marked)
