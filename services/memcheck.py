"""``python -m services.memcheck``: run ``ncpdoom up`` and show that memory stays flat.

Starts ``up`` (4 actors by default, on a free router port, no dashboard) in a fresh run directory,
samples the resident memory (RSS) of every process of the run — ``up`` itself, the router, the learner,
the monitor, each actor and each ViZDoom engine — every ``--interval`` seconds with psutil, prints one
line per sample with the run's figures beside it (environment steps, replay size, updates, messages
the learner dropped, sequences refused as stale), then stops ``up`` with SIGINT and compares the
thirds of the samples taken after ``--warmup-s`` (the replay filling up is growth by design): flat
means the last third's peak total RSS is at most the first third's times ``1 + --tolerance`` plus
``--slack-mb``. Exit status 0 when flat, 1 when not, 2 when ``up`` failed. ``--json FILE`` keeps the
samples. Extra ``--set SECTION.FIELD=VALUE`` flags go to ``up``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import psutil

from services import flags
from services.bus import free_tcp_endpoint

MiB = 2**20
ROLES = ("up", "router", "learner", "monitor", "actors", "engines")


def role_of(cmdline: list[str]) -> str:
    """Which part of the run a process is, from its command line."""
    if cmdline and os.path.basename(cmdline[0]) == "vizdoom":
        return "engines"
    line = " ".join(cmdline)
    for module, role in (
        ("services.router", "router"),
        ("services.learner", "learner"),
        ("services.monitor", "monitor"),
        ("services.actor", "actors"),
        ("services.infer", "infer"),
    ):
        if module in line:
            return role
    return "up" if " up " in f" {line} " else "other"


@dataclass
class Sample:
    t: float  # seconds since `up` started
    rss: dict[str, int]  # role -> bytes, summed over that role's processes
    processes: int
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.rss.values())


def sample_tree(root_pid: int, t: float) -> Sample:
    """RSS of ``root_pid`` and every descendant, summed per role."""
    try:
        root = psutil.Process(root_pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return Sample(t, {}, 0)
    rss: dict[str, int] = {}
    n = 0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            role = role_of(p.cmdline())
            rss[role] = rss.get(role, 0) + p.memory_info().rss
            n += 1
    return Sample(t, rss, n)


def summary_figures(run_dir: Path) -> dict[str, Any]:
    """The figures printed beside each sample, from the monitor's summary.json (empty if none yet)."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
    ln = s.get("learner") or {}
    actors = s.get("actors") or {}
    return {
        "env_steps": s.get("env_steps"),
        "env_steps_per_s": s.get("env_steps_per_s"),
        "actors_alive": s.get("actors_alive"),
        "updates": ln.get("updates"),
        "replay_size": ln.get("replay_size"),
        "learner_env_steps": ln.get("env_steps"),
        "dropped_messages": ln.get("dropped_messages"),
        "stale_sequences": ln.get("stale_sequences"),
        "policy_lag": s.get("policy_lag"),
        "actor_dropped_sequences": sum(int(a.get("dropped_sequences") or 0) for a in actors.values()),
    }


@dataclass
class Verdict:
    thirds_peak_mib: list[float]  # peak total RSS of each third of the measured samples
    role_peaks_mib: dict[str, list[float]]  # the same per role
    limit_mib: float  # the last third's peak may not exceed this
    flat: bool
    samples: int


def verdict(samples: list[Sample], tolerance: float = 0.1, slack_mb: float = 30.0) -> Verdict:
    """Flat: the last third's peak total ≤ the first third's × (1 + tolerance) + slack (MiB)."""
    if len(samples) < 3:
        raise ValueError(f"need at least 3 samples after the warm-up, got {len(samples)}")
    k = len(samples) // 3
    thirds = [samples[:k], samples[k : len(samples) - k], samples[len(samples) - k :]]
    peaks = [max(s.total for s in part) / MiB for part in thirds]
    roles = sorted({r for s in samples for r in s.rss})
    role_peaks = {r: [max(s.rss.get(r, 0) for s in part) / MiB for part in thirds] for r in roles}
    limit = peaks[0] * (1 + tolerance) + slack_mb
    return Verdict(peaks, role_peaks, limit, peaks[2] <= limit, len(samples))


def _fmt(v: Any, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def format_sample(s: Sample) -> str:
    mib = {r: s.rss.get(r, 0) / MiB for r in ROLES}
    f = s.figures
    return (
        f"{s.t:6.0f}s  total {s.total / MiB:7.0f} MiB  "
        + "  ".join(f"{r} {mib[r]:5.0f}" for r in ROLES)
        + f"  | procs {s.processes}  steps {_fmt(f.get('env_steps'), ',')}"
        f"  replay {_fmt(f.get('replay_size'))}  upd {_fmt(f.get('updates'))}"
        f"  dropped {_fmt(f.get('dropped_messages'))}  stale {_fmt(f.get('stale_sequences'))}"
        f"  actor-drops {_fmt(f.get('actor_dropped_sequences'))}"
    )


def up_command(args: argparse.Namespace, run_dir: Path, endpoint: str) -> list[str]:
    minutes = (args.warmup_s + 60 * args.minutes) / 60 + 2  # `up` outlives the sampling; stopped by us
    argv = [sys.executable, "-m", "services.cli", "up", "--router", endpoint, "--run-dir", str(run_dir)]
    argv += ["--actors", str(args.actors), "--max-minutes", f"{minutes:g}", "--print-every", "30"]
    argv += ["--set", "monitor.http_port=0"]
    for override in args.overrides:
        argv += ["--set", override]
    return argv


def measure(args: argparse.Namespace, run_dir: Path, out: Any = sys.stdout) -> tuple[list[Sample], int]:
    """Run `up`, sample until warm-up + minutes are over, stop it; (samples, `up`'s exit status)."""
    endpoint = free_tcp_endpoint()
    log_path = run_dir / "memcheck-up.out"
    run_dir.mkdir(parents=True, exist_ok=True)
    samples: list[Sample] = []
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            up_command(args, run_dir, endpoint),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            process_group=0,
        )
    start = time.monotonic()
    end = start + args.warmup_s + 60 * args.minutes
    try:
        while time.monotonic() < end and proc.poll() is None:
            s = sample_tree(proc.pid, time.monotonic() - start)
            s.figures = summary_figures(run_dir)
            samples.append(s)
            print(
                ("warm-up " if s.t < args.warmup_s else "        ") + format_sample(s), file=out, flush=True
            )
            time.sleep(max(0.0, args.interval - (time.monotonic() - start - s.t)))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                code = proc.wait(90)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
        else:
            code = proc.returncode
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
    return samples, code


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.memcheck",
        description=__doc__.split("\n")[0],
        formatter_class=flags.HelpFormatter,
    )
    parser.add_argument("--actors", type=int, default=4, help="actor processes of the `up` it watches")
    parser.add_argument("--minutes", type=float, default=4.0, help="measured time after the warm-up")
    parser.add_argument("--warmup-s", type=float, default=60.0, help="samples shown but not compared")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between samples")
    parser.add_argument("--tolerance", type=float, default=0.1, help="allowed relative growth")
    parser.add_argument("--slack-mb", type=float, default=30.0, help="allowed absolute growth (MiB)")
    parser.add_argument("--run-dir", default=None, help="up's run directory (unset: a fresh temporary one)")
    flags.add_json_flag(parser, "the samples and the verdict")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field of the run (repeatable)",
    )
    args = parser.parse_args(argv)
    with flags.json_on_stdout(args.json):
        return check(args)


def check(args: argparse.Namespace) -> int:
    """Run ``up`` under the sampler, print the verdict: 0 flat, 1 growing, 2 no measurement."""
    with tempfile.TemporaryDirectory(prefix="ncpdoom-memcheck-") as tmp:
        run_dir = Path(args.run_dir) if args.run_dir else Path(tmp) / "run"
        samples, code = measure(args, run_dir, sys.stdout)  # stderr under --json -
        measured = [s for s in samples if s.t >= args.warmup_s]
        if code != 0 or len(measured) < 3:
            print(f"memcheck: `up` exited with {code} after {len(samples)} samples; see {run_dir}")
            with contextlib.suppress(OSError):
                print((run_dir / "memcheck-up.out").read_text()[-3000:])
            return 2
        v = verdict(measured, args.tolerance, args.slack_mb)
    print(f"\nmemcheck: {args.actors} actors, {v.samples} samples after a {args.warmup_s:g} s warm-up")
    print("peak RSS per third (MiB):  total " + " / ".join(f"{p:.0f}" for p in v.thirds_peak_mib))
    for role, peaks in v.role_peaks_mib.items():
        print(f"  {role:8s} " + " / ".join(f"{p:.0f}" for p in peaks))
    print(f"last third peak {v.thirds_peak_mib[2]:.0f} MiB, limit {v.limit_mib:.0f} MiB: ", end="")
    print("FLAT" if v.flat else "GROWING")
    if args.json:
        data = {"args": vars(args), "verdict": asdict(v), "samples": [{**asdict(s)} for s in samples]}
        flags.write_json(args.json, data, indent=1)
    return 0 if v.flat else 1


if __name__ == "__main__":
    sys.exit(main())
