"""``ncpdoom bench chaos``: ``ncpdoom up`` under a seeded schedule of faults, and what it came through.

One ``ncpdoom up`` (router, learner, actors, monitor; ``--max-minutes``, default 30, ``--quick``: 5) on
the scenario's default settings, plus one actor of the soak's own in a network namespace of its own,
joined by a veth pair (another host, as far as TCP can tell). On a schedule drawn from ``--schedule-seed``
the soak injects, one at a time, each fault at least once:

* ``kill``: SIGKILL of one of ``up``'s children drawn at random (an actor, the learner, the monitor or
  the router); ``up`` restarts it. Observed: the new process, then a healthy run again (a new summary
  with every actor and the learner alive and the learner's updates rising).
* ``partition``: the namespace's end of the veth pair is set down for 30 s, then up again. Observed:
  what the monitor shows of that actor meanwhile, that it is the same process afterwards, and when it is
  back (alive, beating, its episodes counted again). Needs root and ``ip`` (``ip netns``); where either
  is missing the fault is skipped and the report says why.
* ``clock``: the monitor's wall clock is stepped (``common.clock``: the offset file named by
  ``NCPDOOM_CLOCK_OFFSET_FILE``, which ``up``'s children inherit) by minutes to a day, either way, and
  held for twice ``monitor.stale_after_s``. Observed: the summaries' time moved, no actor shown ``hung``
  or ``gone``, no actor restarted.
* ``corrupt``: once an older checkpoint exists, the learner is stopped (SIGSTOP),
  ``RUN_DIR/checkpoints/latest.pt`` truncated, overwritten with random bytes or emptied in place (its
  hard-linked ``ckpt-N.pt`` with it), and the learner SIGKILLed: ``up``'s restart meets the damaged file.
  Observed: the learner's exits, whether it trains again and from what. If it does not within 150 s the
  check fails and the soak puts the saved file back so that the rest of the schedule can run.

Meanwhile a Zenoh client in this process records every weights message, learner stats and heartbeat.
At the end (``up`` stops itself and runs its final evaluation, ``--final-eval-tests``, default 5; 1
with ``--quick``) the checks: no actor killed because of the clock (no hung restart at all: no hang is
injected), every loss finite and non-finite batches counted by the learner, weights versions and the
learner's policy version never going back (per learner epoch when the weights carry one), every fault
recovered from, ``up`` ending with 0, and the final evaluation at least the scenario's target (basic: 70).
``--json FILE`` writes every fault, its time, what was observed and the checks; docs/reliability/report.py
renders it into docs/reliability.md.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from common.clock import OFFSET_FILE_ENV
from common.config import Config, NetConfig
from common.wire import codec, keys
from services import procs
from services.bench.shared import Result, format_table, with_fields
from services.procs import stop_event

KINDS = ("kill", "partition", "clock", "corrupt")
KILL_TARGETS = ("actor", "learner", "monitor", "router")
PARTITION_S = 30.0
RECOVER_S = 150.0  # how long a fault's recovery may take before it counts as not recovered
WARMUP_S = 45.0  # no fault before this, nor in the last this many seconds (the final checkpoint)
NS_ACTOR = "actor-ns"
HUNG_LINE = "hung (token held"


class VethNamespace:
    """A network namespace joined to this one by a veth pair; its end of the pair can be cut."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.ns = f"ncpdoom-c{tag}"
        self.host_if, self.ns_if = f"ncpc{tag}h", f"ncpc{tag}n"
        subnet = 16 + (os.getpid() // 7) % 200
        self.host_ip, self.ns_ip = f"10.78.{subnet}.1", f"10.78.{subnet}.2"

    def create(self) -> str | None:
        """Set it up; None if done, else why it cannot be done here."""
        if shutil.which("ip") is None:
            return "no `ip` command (iproute2)"
        problem = procs.can_run("ip", "netns", "add", self.ns)
        if problem is not None:
            return f"`ip netns add` is not permitted here (needs root): {problem}"
        steps = [
            ["ip", "link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if],
            ["ip", "link", "set", self.ns_if, "netns", self.ns],
            ["ip", "addr", "add", f"{self.host_ip}/30", "dev", self.host_if],
            ["ip", "link", "set", self.host_if, "up"],
            *self.inside(["ip", "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if]),
            *self.inside(["ip", "link", "set", self.ns_if, "up"]),
            *self.inside(["ip", "link", "set", "lo", "up"]),
        ]
        for step in steps:
            problem = procs.can_run(*step)
            if problem is not None:
                self.delete()
                return f"cannot set up a veth pair ({' '.join(step)}): {problem}"
        return None

    def inside(self, argv: list[str]) -> list[list[str]]:
        return [["ip", "netns", "exec", self.ns, *argv]]

    def link(self, up: bool) -> str | None:
        """Set the namespace's end up or down (the host's end, and its address, stay): None if done."""
        return procs.can_run(
            "ip", "netns", "exec", self.ns, "ip", "link", "set", self.ns_if, "up" if up else "down"
        )

    def delete(self) -> None:
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)  # takes its veth end along
        subprocess.run(["ip", "link", "del", self.host_if], capture_output=True)


@dataclass
class Fault:
    at_s: float  # planned, seconds from the start of `up`
    kind: str
    target: str = ""
    detail: dict[str, Any] = field(default_factory=dict)


def plan_faults(rng: random.Random, duration_s: float, partition: bool, actors: list[str]) -> list[Fault]:
    """The schedule between :data:`WARMUP_S` and the end minus it: every kind once (``partition`` only if
    possible) in a random order, then random kinds, one about every 75 s (none more in a run of 5
    minutes or less: the four take most of it)."""
    kinds = [k for k in KINDS if partition or k != "partition"]
    span = max(0.0, duration_s - 2 * WARMUP_S)
    n = len(kinds) if duration_s <= 300 else max(len(kinds), int(span // 75.0))
    first = rng.sample(kinds, len(kinds))
    weights = {"kill": 4, "partition": 2, "clock": 2, "corrupt": 1}
    more = rng.choices(kinds, weights=[weights[k] for k in kinds], k=n - len(kinds))
    chosen = first + more
    if len(chosen) > 1 and chosen[-1] == "corrupt":  # never the last: its recovery must be seen
        chosen[-1], chosen[-2] = chosen[-2], chosen[-1]
    step = span / len(chosen)
    faults = []
    bag: list[str] = []  # kill targets: every role once, in a random order, before any again
    offset = 0.0
    for i, kind in enumerate(chosen):
        f = Fault(round(WARMUP_S + i * step + rng.uniform(0, 0.25 * step), 1), kind)
        if kind == "kill":
            if not bag:
                bag = rng.sample(KILL_TARGETS, len(KILL_TARGETS))
            role = bag.pop()
            f.target = rng.choice(actors) if role == "actor" else role
        elif kind == "partition":
            f.target = NS_ACTOR
        elif kind == "clock":
            while True:
                new = rng.choice((-1, 1)) * rng.choice((120.0, 600.0, 3600.0, 86400.0))
                if new != offset:
                    break
            f.detail["offset_s"], offset = new, new
            f.target = "monitor"
        else:
            f.target = "learner"
            f.detail["how"] = rng.choice(("truncate", "garbage", "empty"))
        faults.append(f)
    return faults


def epoch_of(message: Any) -> Any:
    """The learner epoch a message carries (a field whose name has ``epoch`` in it), or None."""
    names: tuple[str, ...] = getattr(message, "_fields", ()) or getattr(message, "__struct_fields__", ())
    for name in names:
        if "epoch" in name:
            return getattr(message, name)
    return None


class Observer:
    """What a Zenoh client sees of the run: weights versions, learner stats, heartbeats (thread-safe)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.lock = threading.Lock()
        self.weights: list[tuple[float, int, Any]] = []  # (arrival, version, epoch or None)
        self.weights_rejected = 0
        self.stats: list[tuple[float, Any]] = []
        self.stats_rejected = 0
        self.beats: list[tuple[float, str, str, int, int]] = []  # (arrival, role, id, version, env_steps)

    def on_weights(self, sample: Any) -> None:
        try:
            m = codec.decode_weights(
                sample.payload.to_bytes(), model_name=self.cfg.model.name, scenario=self.cfg.env.scenario
            )
        except Exception:
            with self.lock:
                self.weights_rejected += 1
            return
        with self.lock:
            self.weights.append((time.monotonic(), m.version, epoch_of(m)))

    def on_stats(self, sample: Any) -> None:
        try:
            s = codec.decode_stats(sample.payload.to_bytes())
        except Exception:
            with self.lock:
                self.stats_rejected += 1
            return
        with self.lock:
            self.stats.append((time.monotonic(), s))

    def on_beat(self, sample: Any) -> None:
        with contextlib.suppress(Exception):
            b = codec.decode_heartbeat(sample.payload.to_bytes())
            with self.lock:
                self.beats.append((time.monotonic(), b.role, b.id, b.policy_version, b.env_steps))

    def last_stats(self) -> Any:
        with self.lock:
            return self.stats[-1][1] if self.stats else None

    def stats_since(self, t: float) -> list[Any]:
        with self.lock:
            return [s for at, s in self.stats if at >= t]


class Stopped(Exception):
    """SIGINT or SIGTERM reached the soak: it stops ``up`` and reports what it has."""


class Soak:
    """One ``up`` under faults: its processes, its files, the observer, the fault log."""

    def __init__(self, cfg: Config, run_dir: Path, minutes: float, actors: int, final_tests: int) -> None:
        self.cfg, self.run_dir, self.minutes = cfg, run_dir, minutes
        self.actors = [f"actor-{i}" for i in range(actors)]
        self.final_tests = final_tests
        self.logs = run_dir / "logs"
        self.up_log = run_dir / "chaos-up.log"
        self.offset_file = run_dir / "clock-offset"
        self.checkpoint = run_dir / "checkpoints" / "latest.pt"
        self.veth: VethNamespace | None = None
        self.up: subprocess.Popen | None = None
        self.ns_actor: subprocess.Popen | None = None
        self.ns_starts = 0
        self.started = 0.0
        self.observer = Observer(cfg)
        self.events: list[dict[str, Any]] = []
        self.stop = stop_event()

    # -- processes ------------------------------------------------------------------------------------

    def start(self, endpoint: str, config: Path) -> None:
        self.endpoint, self.config = endpoint, config
        self.offset_file.write_text("0\n")
        argv = [sys.executable, "-m", "services.up", "--config", str(config), "--run-dir", str(self.run_dir)]
        argv += ["--router", endpoint, "--actors", str(len(self.actors)), "--max-minutes", str(self.minutes)]
        argv += ["--restarts", "1000", "--final-eval-tests", str(self.final_tests), "--print-every", "10"]
        argv += ["--secure"]  # logins and access rules: the router listens where another host reaches it
        env = {**os.environ, OFFSET_FILE_ENV: str(self.offset_file), "PYTHONUNBUFFERED": "1"}
        self.up = procs.start(argv, self.up_log, env=env)
        self.started = time.monotonic()
        if self.veth is not None:
            self.start_ns_actor()

    def start_ns_actor(self) -> None:
        from services.up import actor_priority

        assert self.veth is not None
        nice, idle = actor_priority(self.cfg)
        n = len(self.actors)
        argv = [
            sys.executable,
            "-m",
            "services.actor",
            "--config",
            str(self.config),
            "--connect",
            self.endpoint,
        ]
        argv += ["--id", NS_ACTOR, "--index", str(n), "--num-actors", str(n + 1), "--inference", "local"]
        argv += ["--set", f"actor.nice={nice}", "--set", f"actor.idle_priority={str(idle).lower()}"]
        argv += ["--user", "actor", "--password-file", str(self.password("actor"))]
        self.logs.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.ns_actor = procs.start(self.veth.inside(argv)[0], self.logs / f"{NS_ACTOR}.log", env=env)
        self.ns_starts += 1

    def password(self, role: str) -> Path:
        """``role``'s password file, which ``up --secure`` writes before it starts any child."""
        from services.security import password_path

        path = password_path(self.run_dir / "secrets", role)
        procs.wait_until(lambda: path.is_file() or None, f"{path} from `up --secure`", 60.0)
        return path

    def ns_actor_pid(self) -> int | None:
        """The actor's own pid (``ip netns exec`` execs it: the same process)."""
        return self.ns_actor.pid if self.ns_actor is not None and self.ns_actor.poll() is None else None

    def child(self, name: str) -> psutil.Process | None:
        """``up``'s running child ``name``: ``router``, ``learner``, ``monitor`` or an actor id."""
        if self.up is None:
            return None
        needle = f"services.{name} " if name in ("router", "learner", "monitor") else f"--id {name} "
        with contextlib.suppress(psutil.Error):
            for p in psutil.Process(self.up.pid).children():
                with contextlib.suppress(psutil.Error):
                    if needle in " ".join(p.cmdline()) + " " and p.status() != psutil.STATUS_ZOMBIE:
                        return p
        return None

    def up_output(self) -> str:
        return self.up_log.read_text(errors="replace") if self.up_log.is_file() else ""

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def summary(self) -> Any:
        from services.up import read_summary

        return read_summary(self.run_dir / "summary.json")

    # -- waiting --------------------------------------------------------------------------------------

    def wait(self, probe: Callable[[], Any], timeout: float, every: float = 0.5) -> tuple[Any, float | None]:
        """Poll ``probe`` until truthy or ``timeout``: (its value, seconds it took) or (None, None). Also
        restarts the namespace actor if it died (recorded) and gives up at once if ``up`` ended."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            self.tend()
            if self.up is None or self.up.poll() is not None:
                return None, None
            got = probe()
            if got:
                return got, time.monotonic() - t0
            time.sleep(every)
        return None, None

    def tend(self) -> None:
        if self.stop.is_set():
            raise Stopped
        if self.veth is not None and self.ns_actor is not None and self.ns_actor.poll() is not None:
            code = self.ns_actor.returncode
            self.events.append({"at_s": round(self.elapsed(), 1), "event": f"{NS_ACTOR} exited with {code}"})
            self.start_ns_actor()

    def healthy(self, after_wall: float, after_mono: float) -> Callable[[], Any]:
        """A probe: a summary built after ``after_wall`` (the monitor's clock) with every actor and the
        learner alive, and the learner's updates rising over the stats received since ``after_mono``
        (a learner that fell back to an older checkpoint counts from there)."""
        offset = self.offset()

        def probe() -> Any:
            s = self.summary()
            if s is None or s.time < after_wall + offset or not s.learner.alive:
                return None
            expected = [*self.actors, *([NS_ACTOR] if self.veth is not None else [])]
            if any(s.actors.get(a) is None or s.actors[a].state != "alive" for a in expected):
                return None
            since = self.observer.stats_since(after_mono)
            return s if len(since) >= 2 and since[-1].updates > since[0].updates else None

        return probe

    def offset(self) -> float:
        with contextlib.suppress(OSError, ValueError):
            return float(self.offset_file.read_text())
        return 0.0

    def updates(self) -> int:
        last = self.observer.last_stats()
        return int(last.updates) if last is not None else 0

    # -- faults ---------------------------------------------------------------------------------------

    def inject(self, fault: Fault) -> dict[str, Any]:
        return getattr(self, f"_{fault.kind}")(fault)

    def _kill(self, fault: Fault) -> dict[str, Any]:
        victim = self.child(fault.target)
        if victim is None:
            return {"ok": False, "observed": f"`up` runs no {fault.target} at this moment"}
        mono, wall = time.monotonic(), time.time()
        victim.send_signal(signal.SIGKILL)
        new, restarted = self.wait(lambda: (p := self.child(fault.target)) and p.pid != victim.pid and p, 90)
        _, healthy = self.wait(self.healthy(wall, mono), RECOVER_S)
        return {
            "ok": restarted is not None and healthy is not None,
            "pid": victim.pid,
            "new_pid": new.pid if new else None,
            "restarted_after_s": _round(restarted),
            "healthy_after_s": _round(healthy),
            "observed": (
                f"restarted by `up` after {_s(restarted)}; every process alive and the learner updating "
                f"again after {_s(healthy)}"
            ),
        }

    def _partition(self, fault: Fault) -> dict[str, Any]:
        assert self.veth is not None
        pid = self.ns_actor_pid()
        s0 = self.summary()
        episodes0 = s0.actors[NS_ACTOR].episodes if s0 is not None and NS_ACTOR in s0.actors else 0
        problem = self.veth.link(False)
        if problem is not None:
            return {"ok": False, "observed": f"cannot cut the link: {problem}"}
        t0, states = time.monotonic(), list[str]()
        first_not_alive: float | None = None
        try:
            while time.monotonic() - t0 < PARTITION_S:
                s = self.summary()
                state = s.actors[NS_ACTOR].state if s is not None and NS_ACTOR in s.actors else None
                if state is not None and (not states or states[-1] != state):
                    states.append(state)
                if state not in (None, "alive") and first_not_alive is None:
                    first_not_alive = time.monotonic() - t0
                self.tend()
                time.sleep(0.5)
        finally:
            restored = self.veth.link(True)
        t1 = time.monotonic()

        def back() -> Any:
            s = self.summary()
            a = s.actors.get(NS_ACTOR) if s is not None else None
            return a is not None and a.state == "alive" and a.episodes > episodes0 and s

        _, back_s = self.wait(back, RECOVER_S)
        same = self.ns_actor_pid() == pid and pid is not None
        held = max((b[4] for b in self.observer.beats if b[2] == NS_ACTOR and b[0] >= t1), default=0)
        return {
            "ok": restored is None and back_s is not None and same,
            "pid": pid,
            "same_process": same,
            "states_during": states,
            "not_alive_after_s": _round(first_not_alive),
            "back_after_s": _round(back_s),
            "env_steps_after": held,
            "observed": (
                f"the monitor showed it {' then '.join(states) or 'nothing'} during the {PARTITION_S:.0f} s "
                f"cut (not alive after {_s(first_not_alive)}); after the link came back it was alive with "
                f"new episodes after {_s(back_s)}, {'the same process' if same else 'NOT the same process'}"
            ),
        }

    def _clock(self, fault: Fault) -> dict[str, Any]:
        offset = float(fault.detail["offset_s"])
        pids = {a: getattr(self.child(a), "pid", None) for a in self.actors}
        output_before = len(self.up_output())
        tmp = self.offset_file.with_suffix(".tmp")
        tmp.write_text(f"{offset}\n")
        tmp.replace(self.offset_file)
        t0 = time.monotonic()
        hold = 2 * self.cfg.monitor.stale_after_s + 5
        shifts, bad_states = [], set()
        while time.monotonic() - t0 < hold:
            s = self.summary()
            if s is not None:
                shifts.append(s.time - time.time())
                for a in self.actors:
                    st = s.actors[a].state if a in s.actors else None
                    if st not in (None, "alive"):
                        bad_states.add(f"{a} {st}")
            self.tend()
            time.sleep(0.5)
        after = self.up_output()[output_before:]
        restarts = [line for line in after.splitlines() if "restart" in line and "actor" in line]
        same = all(getattr(self.child(a), "pid", None) == pid for a, pid in pids.items())
        # the last summary's: the first few of the hold may have been built before the step
        moved = shifts[-1] if shifts else None
        states = ", ".join(sorted(bad_states)) or "no actor shown hung or gone"
        return {
            "ok": not bad_states and not restarts and same,
            "offset_s": offset,
            "summary_time_shift_s": _round(moved),
            "actor_states_not_alive": sorted(bad_states),
            "actor_restarts": restarts,
            "observed": (
                f"the monitor's clock stepped to {offset:+.0f} s (its summaries' time moved {_s(moved)}); "
                f"over {hold:.0f} s: {states}, {len(restarts)} actor restarts"
            ),
        }

    def older_checkpoints(self) -> list[Path]:
        """The run's checkpoints other than the one latest.pt names (the learner's fallbacks)."""
        d = self.checkpoint.parent
        with contextlib.suppress(OSError):
            return [p for p in d.glob("ckpt-*.pt") if not os.path.samefile(p, self.checkpoint)]
        return []

    def _corrupt(self, fault: Fault) -> dict[str, Any]:
        # latest.pt is a hard link to the newest ckpt-N.pt, damaged with it: wait (up to 90 s) until an
        # older checkpoint exists for the learner to fall back to, as a run soon has
        self.wait(lambda: self.checkpoint.is_file() and self.older_checkpoints(), 90)
        learner = self.child("learner")
        if learner is None or not self.checkpoint.is_file():
            return {"ok": False, "observed": "no learner or no latest.pt at this moment"}
        older = len(self.older_checkpoints())
        how = fault.detail["how"]
        mono, wall = time.monotonic(), time.time()
        updates_before = self.updates()
        output_before = len(self.up_output())
        learner.send_signal(signal.SIGSTOP)  # no checkpoint lands between the damage and the kill
        time.sleep(0.3)
        saved = self.run_dir / "chaos-latest.pt.saved"
        shutil.copy2(self.checkpoint, saved)
        size = self.checkpoint.stat().st_size
        data = self.checkpoint.read_bytes()
        rng = random.Random(size)
        if how == "truncate":
            data = data[: size // 2]
        elif how == "garbage":
            mid = size // 3
            data = data[:mid] + rng.randbytes(min(4096, size - mid)) + data[mid + 4096 :]
        else:
            data = b""
        self.checkpoint.write_bytes(data)
        learner.send_signal(signal.SIGKILL)
        _, back = self.wait(self.healthy(wall, mono), RECOVER_S)
        put_back = False
        if back is None and self.up is not None and self.up.poll() is None:
            shutil.copy2(saved, self.checkpoint)  # so that the rest of the schedule runs
            put_back = True
            self.wait(self.healthy(wall, mono), RECOVER_S)
        after = self.up_output()[output_before:]
        exits = re.findall(r"learner exited with (-?\d+)", after)
        since = self.observer.stats_since(mono)
        resumed = self.resume_line()
        return {
            "ok": back is not None,
            "how": how,
            "bytes_before": size,
            "bytes_after": len(data),
            "learner_exits": [int(c) for c in exits],
            "older_checkpoints": older,
            "back_after_s": _round(back),
            "learner_resumed": resumed,
            "updates_before": updates_before,
            "updates_at_restart": since[0].updates if since else None,
            "put_back_by_soak": put_back,
            "observed": (
                f"latest.pt {how} ({size:,} -> {len(data):,} bytes, {older} older checkpoints intact); "
                f"learner exits {exits or 'none'}, then "
                + (
                    f"it trained again after {_s(back)} ({resumed or 'no resume line'})"
                    if back is not None
                    else f"did NOT train again within {RECOVER_S:.0f} s; the soak put the file back"
                )
            ),
        }

    def resume_line(self) -> str | None:
        """What the learner's log last said it resumed from, and how many checkpoints it skipped."""
        log = self.logs / "learner.log"
        text = log.read_text(errors="replace") if log.is_file() else ""
        text = text.replace(str(self.run_dir), "RUN_DIR")
        lines = [ln.split(": ", 1)[-1].strip() for ln in text.splitlines() if "ncpdoom.learner" in ln]
        resumed = [ln for ln in lines if re.search(r"resum|fell back|fall back|older checkpoint", ln, re.I)]
        skipped = text.count("skipping checkpoint")
        if not resumed:
            return None
        return resumed[-1][-300:] + (f"; {skipped} unreadable checkpoints skipped in all" if skipped else "")


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 1)


def _s(x: float | None) -> str:
    return "never" if x is None else f"{x:.1f} s"


def checks(
    soak: Soak, code: int | None, final: dict[str, Any] | None, target: float, quick: bool
) -> dict[str, Any]:
    """The soak's verdicts, each ``{"ok", "detail", "required"}``. Every one is required but, in a quick
    (5-minute) soak, the clean final evaluation of the last checkpoint: 30 episodes of a policy trained
    for 5 minutes between faults vary by several points from run to run, more than the evaluation
    window does; the window, as ``--until-score`` judges it, is required instead."""
    o = soak.observer
    out: dict[str, Any] = {}
    output = soak.up_output()
    hung = [ln.strip() for ln in output.splitlines() if HUNG_LINE in ln]
    out["no_actor_killed_by_the_clock"] = {
        "ok": not hung,
        "detail": f"{len(hung)} hung restarts by `up` (no hang was injected: any is a false one)"
        + (f": {hung[:3]}" if hung else ""),
    }
    with o.lock:
        stats = [s for _, s in o.stats]
        weights = list(o.weights)
        beats = list(o.beats)
    losses = [s.loss for s in stats if s.loss is not None]
    bad = [x for x in losses if not math.isfinite(x)]
    fields = sorted({f for s in stats[-1:] for f in s.__struct_fields__ if re.search("finite|skipped", f)})
    counted = {f: getattr(stats[-1], f) for f in fields} if stats else {}
    out["every_loss_finite"] = {
        "ok": bool(losses) and not bad and o.stats_rejected == 0,
        "detail": f"{len(losses)} stats with a loss, {len(bad)} not finite, {o.stats_rejected} stats "
        f"messages refused by the decoder (a non-finite figure is refused there); largest absolute loss "
        f"{max((abs(x) for x in losses), default=0.0):.4g}",
    }
    out["non_finite_batches_counted"] = {
        "ok": bool(counted),
        "detail": (
            f"the learner's stats count them: {counted}"
            if counted
            else "the learner's stats carry no count of non-finite (skipped) batches"
        ),
    }
    back = []
    last: dict[Any, int] = {}
    epochs = {e for _, _, e in weights}
    for _, v, e in weights:
        key = e if e is not None else "-"
        if key in last and v <= last[key]:
            back.append((last[key], v, e))
        last[key] = v
    glob = [(a[1], b[1]) for a, b in itertools.pairwise(weights) if b[1] <= a[1]]
    out["weights_versions_never_back"] = {
        "ok": bool(weights) and not back and (not glob or None not in epochs),
        "detail": f"{len(weights)} weights messages, versions {weights[0][1] if weights else '-'} to "
        f"{weights[-1][1] if weights else '-'}, {len(epochs - {None})} learner epochs carried; "
        f"{len(back)} steps back within an epoch, {len(glob)} in arrival order over the whole run"
        + (f" {glob[:3]}" if glob else "")
        + (f"; {o.weights_rejected} weights messages refused by the decoder" if o.weights_rejected else ""),
    }
    pv = [int(s.policy_version) for s in stats]
    stats_epochs = [epoch_of(s) for s in stats]
    pv_back = [
        (a, b)
        for (a, b), (ea, eb) in zip(itertools.pairwise(pv), itertools.pairwise(stats_epochs))
        if b < a and ea == eb
    ]
    out["learner_policy_version_never_back"] = {
        "ok": bool(pv) and not pv_back,
        "detail": f"{len(pv)} stats messages, policy version {pv[0] if pv else '-'} to "
        f"{pv[-1] if pv else '-'}, {len(pv_back)} steps back" + (f" {pv_back[:3]}" if pv_back else ""),
    }
    actor_back, incarnations = 0, 0
    seen: dict[str, tuple[int, int]] = {}
    for _, role, id_, v, steps in beats:
        if role != "actor":
            continue
        if id_ not in seen or steps < seen[id_][1]:
            incarnations += 1
        elif v < seen[id_][0]:
            actor_back += 1
        seen[id_] = (v if id_ not in seen or steps < seen[id_][1] else max(v, seen[id_][0]), steps)
    out["actor_versions_never_back"] = {
        "ok": actor_back == 0,
        "detail": f"{sum(1 for b in beats if b[1] == 'actor')} actor heartbeats over {incarnations} actor "
        f"processes: {actor_back} went back to an older version within one process",
    }
    injected = [e for e in soak.events if "kind" in e]
    failed = [f"{e['kind']} {e['target']} at {e['at_s']} s" for e in injected if not e.get("ok")]
    out["every_fault_recovered"] = {
        "ok": bool(injected) and not failed,
        "detail": f"{len(injected) - len(failed)} of {len(injected)} faults recovered from"
        + ("; not: " + ", ".join(failed) if failed else ""),
    }
    out["up_exit_status_0"] = {"ok": code == 0, "detail": f"`up` ended with {code}"}
    end = soak.summary()
    window = end.eval if end is not None else None
    reached = window is not None and window.window_full and (window.mean_score or -math.inf) >= target
    out["evaluation_window_at_least_target"] = {
        "ok": reached,
        "detail": "the last summary's evaluation window (what `up --until-score` stops on): "
        + (
            f"{window.window_episodes} episodes, {'full' if window.window_full else 'not full'}, mean score "
            f"{window.mean_score}, target {target:g}"
            if window is not None
            else "no summary"
        ),
    }
    score = final.get("mean_score") if final else None
    out["final_evaluation_at_least_target"] = {
        "ok": score is not None and score >= target,
        "detail": f"final evaluation of the last checkpoint (`final-eval.json`, clean greedy episodes): mean "
        f"score {score if score is None else round(score, 2)} over {final.get('episodes') if final else 0} "
        f"episodes, target {target:g}" + (" (not required of a 5-minute soak)" if quick else ""),
        "required": not quick,
    }
    for verdict in out.values():
        verdict.setdefault("required", True)
    return out


@contextlib.contextmanager
def namespace(want: bool) -> Iterator[tuple[VethNamespace | None, str | None]]:
    if not want:
        yield None, "not asked for"
        return
    veth = VethNamespace()
    problem = veth.create()
    if problem is not None:
        yield None, problem
        return
    try:
        yield veth, None
    finally:
        veth.delete()


def soak_config(cfg: Config) -> Config:
    """The user's config with what a soak needs: no dashboard or TensorBoard, checkpoints every 15 s
    (a learner killed between two loses little, and there is a latest.pt to damage early)."""
    return with_fields(
        cfg,
        net={"run": "chaos", "connect_timeout_s": 60.0},
        learn={"checkpoint_every_s": min(cfg.learn.checkpoint_every_s, 15.0)},
        monitor={"http_port": 0, "tensorboard": False},
    )


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    from common import scenarios
    from services import bus

    minutes = args.max_minutes or (5.0 if args.quick else 30.0)
    final_tests = 1 if args.quick else 5
    seed = args.schedule_seed
    rng = random.Random(seed)
    target = args.score if args.score is not None else scenarios.get(cfg.env.scenario).target
    cfg = soak_config(cfg)
    with contextlib.ExitStack() as stack:
        if args.run_dir:
            run_dir = Path(args.run_dir).resolve()
            if run_dir.exists() and any(run_dir.iterdir()):
                raise SystemExit(f"bench chaos: {run_dir} is not empty (a soak starts from nothing)")
        else:
            run_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ncpdoom-chaos-"))) / "run"
        run_dir.mkdir(parents=True, exist_ok=True)
        veth, why = stack.enter_context(namespace(not args.no_partition))
        actors = 1 if veth is not None else 2  # two actors in all, the namespace's one included
        soak = Soak(cfg, run_dir, minutes, actors, final_tests)
        soak.veth = veth
        faults = plan_faults(rng, 60 * minutes, veth is not None, soak.actors)
        config = run_dir / "chaos-config.json"
        cfg.save(config)
        endpoint = bus.free_tcp_endpoint(veth.host_ip if veth is not None else "127.0.0.1")
        code: int | None = None
        stopped = False
        skipped: list[dict[str, Any]] = []
        try:
            soak.start(endpoint, config)
            viewer = NetConfig(
                run=cfg.net.run,
                connect=[endpoint],
                connect_timeout_s=60.0,
                user="viewer",
                password_file=str(soak.password("viewer")),
            )
            session = bus.open_session(viewer)
            stack.callback(session.close)
            o = soak.observer
            subs = [
                session.declare_subscriber(keys.weights(cfg.net.run), o.on_weights),
                session.declare_subscriber(keys.stats(cfg.net.run), o.on_stats),
                session.declare_subscriber(keys.heartbeat_all(cfg.net.run), o.on_beat),
            ]
            for f in faults:
                wait = f.at_s - soak.elapsed()
                if wait > 0:
                    soak.wait(lambda: False, wait, every=1.0)
                if soak.up is None or soak.up.poll() is not None:
                    break
                at = soak.elapsed()
                if at > 60 * minutes - WARMUP_S:  # earlier faults took longer than planned
                    skipped.append({"planned_s": f.at_s, "kind": f.kind, "target": f.target, **f.detail})
                    continue
                print(f"[{at:7.1f} s] chaos: {f.kind} {f.target} {f.detail or ''}", flush=True)
                got = soak.inject(f)
                event = {"at_s": round(at, 1), "planned_s": f.at_s, "kind": f.kind, "target": f.target}
                event |= {**f.detail, **got}
                soak.events.append(event)
                print(
                    f"[{soak.elapsed():7.1f} s] chaos: {'ok' if got['ok'] else 'FAILED'}: {got['observed']}",
                    flush=True,
                )
            assert soak.up is not None
            # `up` stops itself at --max-minutes, then runs its final evaluation
            deadline = 60 * minutes + 60 * 25
            while soak.up.poll() is None and soak.elapsed() < deadline:
                soak.tend()
                time.sleep(1.0)
            code = soak.up.poll()
            for s in subs:
                with contextlib.suppress(Exception):
                    s.undeclare()
        except Stopped:
            stopped = True
            print("chaos: stopped by a signal: stopping `up`, reporting what was seen", flush=True)
        finally:
            if soak.ns_actor is not None:
                procs.stop(soak.ns_actor, 20.0, name=NS_ACTOR)
            if soak.up is not None and soak.up.poll() is None:
                code = procs.stop(soak.up, 120.0, name="up")
        final = None
        with contextlib.suppress(OSError, ValueError, KeyError):
            final = json.loads((run_dir / "final-eval.json").read_text())["overall"]
        verdicts = checks(soak, code, final, target, minutes <= 5.0)
        last = soak.summary()
        o = soak.observer
        result: dict[str, Any] = {
            "name": "chaos",
            "scenario": cfg.env.scenario,
            "model": cfg.model.name,
            "minutes": minutes,
            "schedule_seed": seed,
            "actors": {"up": len(soak.actors), "namespace": 1 if veth is not None else 0},
            "partition": {"possible": veth is not None, "why_not": why if veth is None else None},
            "settings": {
                "checkpoint_every_s": cfg.learn.checkpoint_every_s,
                "stale_after_s": cfg.monitor.stale_after_s,
                "heartbeat_period_s": cfg.net.heartbeat_period_s,
                "final_eval_tests": final_tests,
            },
            "faults": [e for e in soak.events if "kind" in e],
            "skipped_faults": skipped,
            "other_events": [e for e in soak.events if "kind" not in e],
            "up_exit_status": code,
            "stopped_early": stopped,
            "up_restart_lines": [ln.strip() for ln in soak.up_output().splitlines() if "restart" in ln][:200],
            "final_eval": final,
            "last_summary": None
            if last is None
            else {
                "env_steps": last.env_steps,
                "updates": last.learner.updates,
                "policy_version": last.learner.policy_version,
                "eval_window_score": last.eval.mean_score,
                "eval_window_episodes": last.eval.window_episodes,
            },
            "observed": {
                "weights_messages": len(o.weights),
                "stats_messages": len(o.stats),
                "heartbeats": len(o.beats),
            },
            "checks": verdicts,
            "passed": all(v["ok"] for v in verdicts.values() if v["required"]),
            "ratio": None,
        }
        if args.run_dir:
            result["run_dir"] = str(run_dir)
    header = ("at s", "fault", "target", "ok", "observed")
    rows = [(e["at_s"], e["kind"], e["target"], e["ok"], e["observed"][:90]) for e in result["faults"]]
    table = format_table(header, rows)
    for name, v in verdicts.items():
        table += f"\n{'ok    ' if v['ok'] else 'FAILED'} {name}: {v['detail']}"
    if veth is None:
        table += f"\npartition not injected: {why}"
    return result, table
