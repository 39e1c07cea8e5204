"""What the benchmarks share: side-by-side timing, the table, the machine, synthetic experience, the
result type, sizes, config tweaks, a router, runs of ``ncpdoom up`` and the progress bar.

Shared machines are noisy, so every benchmark measures its two sides *side by side in one run*: the
sides take turns in short rounds (A B B A A B ...) and each side's figure is the median over its
rounds (:func:`interleave`); the ratio of the medians is what a benchmark reports. Absolute times are
given too, but only the ratios are comparable from run to run. Wall time is the measure; the CPU time
of this process is recorded beside it (on a loaded machine a single-threaded side's CPU time is the
steadier figure).

Every child is exec'd (``python -m services.<role>``, through :mod:`services.procs`) or started with
multiprocessing's spawn, never forked with a live Zenoh session.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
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


@dataclass(frozen=True)
class Timing:
    """Per-call medians over the rounds of one side."""

    wall_s: float  # median wall seconds per call
    cpu_s: float  # median CPU seconds (this process) per call
    calls: int  # calls measured in all
    rounds: int

    def to_dict(self) -> dict[str, float | int]:
        return {"wall_s": self.wall_s, "cpu_s": self.cpu_s, "calls": self.calls, "rounds": self.rounds}


def interleave(
    sides: dict[str, Callable[[], Any]], rounds: int = 5, round_s: float = 0.3, warmup: int = 2
) -> dict[str, Timing]:
    """Time each side's zero-argument call in alternating rounds of about ``round_s`` seconds.

    Each side is warmed up, calibrated to a call count that fills a round, then run for ``rounds``
    rounds, the order of the sides flipping every round so neither always runs first.
    """
    names = list(sides)
    counts: dict[str, int] = {}
    for name in names:
        fn = sides[name]
        for _ in range(warmup):
            fn()
        t0, n = time.perf_counter(), 0
        while True:
            fn()
            n += 1
            if time.perf_counter() - t0 >= round_s / 4 or n >= 10_000:
                break
        per_call = (time.perf_counter() - t0) / n
        counts[name] = max(1, int(round_s / max(per_call, 1e-9)))
    walls: dict[str, list[float]] = {n: [] for n in names}
    cpus: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else reversed(names):
            fn, k = sides[name], counts[name]
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(k):
                fn()
            walls[name].append((time.perf_counter() - w0) / k)
            cpus[name].append((time.process_time() - c0) / k)
    return {
        n: Timing(statistics.median(walls[n]), statistics.median(cpus[n]), counts[n] * rounds, rounds)
        for n in names
    }


def format_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A plain aligned text table (numbers right-aligned)."""
    cells = [[_cell(v) for v in row] for row in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = []
    for j, row in enumerate(cells):
        parts = [
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        lines.append("  ".join(parts))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        if v != v:  # NaN
            return "-"
        a = abs(v)
        if a >= 1000:
            return f"{v:,.0f}"
        if a >= 100:
            return f"{v:.1f}"
        if a >= 1 or a == 0:
            return f"{v:.2f}"
        if a >= 1e-3:
            return f"{v:.4f}"
        return f"{v:.2e}"
    return "-" if v is None else str(v)


def machine() -> dict[str, Any]:
    """The CPU model, core count and library versions (for the report)."""
    import os
    import platform

    import torch

    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


def synthetic_sequences(
    n: int, seq_len: int, frame_size: int, state_size: int, seed: int = 0, num_actions: int = 3
) -> list[Any]:
    """``n`` valid mid-episode sequences of random frames (the networks' cost does not depend on the
    pixels) and actions below ``num_actions``, for the learner and transport benchmarks."""
    from common.sequences import Sequence

    rng = np.random.default_rng(seed)
    t = seq_len
    return [
        Sequence(
            obs=rng.integers(0, 256, (t + 1, frame_size, frame_size), dtype=np.uint8),
            actions=rng.integers(0, num_actions, t).astype(np.uint8),
            rewards=(rng.normal(size=t) * 0.01).astype(np.float32),
            terminated=np.zeros(t, dtype=bool),
            truncated=np.zeros(t, dtype=bool),
            mask=np.ones(t, dtype=bool),
            state=(rng.random(state_size, dtype=np.float32) - 0.5),
            first=bool(i % 8 == 0),
            policy_version=0,  # no learner refuses a version at or below its own
        )
        for i in range(n)
    ]
