"""Measure how a wait for a router that never comes ends: by a client's ``--timeout``, or by a stop.

    .venv/bin/python docs/reliability/waits.py --repeats 3 --json docs/reliability/waits.json

For each of watch, health, the monitor, an actor and the learner, told to wait for ever
(``net.connect_timeout_s = -1``) on a free port nobody listens on: once it logs that it waits, SIGTERM
(then, in another start, SIGINT) is sent, and the seconds from the signal to the process's exit and
its exit status are recorded (and the seconds to its ``stopped by ...`` line: the wait's end, before
the interpreter's teardown), ``--repeats`` times each. Then ``watch --once --timeout 2`` and
``health --timeout 2`` under deploy/ncpdoom.toml (which waits for ever): the seconds from start to
exit (the interpreter's start included) and the status. docs/reliability/report.py renders the JSON
into docs/reliability.md; tests/services/test_waits.py asserts the behaviour with wide margins.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from services.bus import free_tcp_endpoint  # noqa: E402

WAITERS = {  # who: its command line after `python -m services.cli`
    "watch": ["watch", "--once", "--timeout", "600"],
    "health": ["health", "--role", "learner", "--timeout", "600"],
    "monitor": ["monitor", "--run-dir", "{tmp}/run"],
    "actor": ["actor", "--id", "actor-0", "--inference", "local"],
    "learner": ["learner", "--run-dir", "{tmp}/run"],
}
CHEAP = {
    "NCPDOOM__ACTOR__ENVS": "1",
    "NCPDOOM__MONITOR__HTTP_PORT": "0",
    "NCPDOOM__MONITOR__TENSORBOARD": "false",
}


def env(**extra: str) -> dict[str, str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("NCPDOOM__")}
    return {**base, "PYTHONUNBUFFERED": "1", **CHEAP, **extra}


def stop_once(who: str, sig: signal.Signals, tmp: Path) -> dict[str, Any]:
    """One start of ``who``, waiting for ever; ``sig`` once it says it waits; seconds to its exit."""
    endpoint = free_tcp_endpoint()
    argv = [sys.executable, "-m", "services.cli", *[a.format(tmp=tmp) for a in WAITERS[who]]]
    child_env = env(
        NCPDOOM__NET__CONNECT=json.dumps([endpoint]),
        NCPDOOM__NET__CONNECT_TIMEOUT_S="-1",
        NCPDOOM__NET__CONNECT_LOG_EVERY_S="0.5",
    )
    proc = subprocess.Popen(
        argv, cwd=ROOT, env=child_env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True, process_group=0,
    )  # fmt: skip
    assert proc.stderr is not None
    try:
        while "waiting for a zenoh router" not in (line := proc.stderr.readline()):
            if not line:
                raise RuntimeError(f"{who} exited before it waited: {proc.wait()}")
        t0 = time.monotonic()
        proc.send_signal(sig)
        rest, seen = "", None
        while line := proc.stderr.readline():  # the line saying it stopped: the wait is over
            rest += line
            if seen is None and "stopped by" in line:
                seen = time.monotonic() - t0
        code = proc.wait(60)
        seconds = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return {
        "stopped_line_s": None if seen is None else round(seen, 3),
        "seconds": round(seconds, 3),
        "exit": code,
        "traceback": "Traceback" in rest,
    }


def timeout_once(argv: list[str]) -> dict[str, Any]:
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, *argv, "--config", str(ROOT / "deploy" / "ncpdoom.toml")],
        cwd=ROOT,
        env=env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    return {"seconds": round(time.monotonic() - t0, 3), "exit": done.returncode}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="starts per process and signal (default 3)")
    parser.add_argument("--json", required=True, metavar="FILE", help="write the figures here")
    args = parser.parse_args(argv)
    stops: dict[str, dict[str, list[dict[str, Any]]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for who in WAITERS:
            for sig in (signal.SIGTERM, signal.SIGINT):
                runs = [stop_once(who, sig, Path(tmp) / f"{who}-{sig.name}-{i}") for i in range(args.repeats)]
                stops.setdefault(who, {})[sig.name] = runs
                worst = max(r["seconds"] for r in runs)
                line = max(r["stopped_line_s"] or 0.0 for r in runs)
                print(
                    f"{who} {sig.name}: exits {sorted({r['exit'] for r in runs})}, its line after at most "
                    f"{line:.2f} s, exit after at most {worst:.2f} s"
                )
    free = free_tcp_endpoint()
    timeouts = {
        "watch --once --timeout 2": timeout_once(
            ["-m", "services.cli", "watch", "--once", "--timeout", "2", "--connect", free]
        ),
        "health --timeout 2": timeout_once(
            ["-m", "services.health", "--role", "learner", "--timeout", "2", "--connect", free]
        ),
    }
    report = {
        "command": "docs/reliability/waits.py --repeats " + str(args.repeats),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "repeats": args.repeats,
        "stops": stops,
        "timeouts": timeouts,
    }
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
