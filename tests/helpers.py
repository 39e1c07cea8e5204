"""What several test files share on top of tests/processes.py: cheap service settings as ``--set`` arguments,
one way to start a logged child process, the feeds a client watches a run on, an ``ncpdoom up`` driver,
and small builders (a blank sequence, a tiny learner config)."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

import numpy as np
import psutil
import zenoh
from processes import (
    REPO,
    Collector,
    assert_all_gone,
    child_env,
    new_tag,
    still_running,
    stop_tree,
    tree,
    wait_for,
)

from common.config import load_config
from common.sequences import Sequence
from common.wire import codec, keys
from services import bus

T = TypeVar("T")
Settings = dict[str, dict[str, Any]]  # section -> field -> value

# Cheap settings for a whole service (one environment per actor, 30-step episodes, tiny replay and
# batches); ``net`` is each test file's own (its run name), see :func:`cheap`.
CHEAP: Settings = {
    "env": {"timeout_tics": 120},  # episodes of at most 30 steps
    "replay": {"seq_len": 6, "burn_in": 2, "min_size": 8, "capacity": 400},
    "learn": {"batch_size": 4, "replay_ratio": 2.0, "publish_every": 2, "checkpoint_every_s": 600},
    "actor": {"envs": 1, "eval_share": 0.3, "send_sequences": 2, "send_interval_s": 0.2},
    "monitor": {"period_s": 0.5, "print_period_s": 0, "window": 1000, "http_port": 0, "tensorboard": False},
}


def merged(base: Settings, **sections: dict[str, Any]) -> Settings:
    """``base`` with the fields of ``sections`` changed or added (section by section)."""
    return {s: {**base.get(s, {}), **sections.get(s, {})} for s in dict.fromkeys([*base, *sections])}


def cheap(run: str, **sections: dict[str, Any]) -> Settings:
    """:data:`CHEAP` for the run ``run`` (30 s to connect), with ``sections`` changed or added."""
    return merged(merged(CHEAP, net={"run": run, "connect_timeout_s": 30}), **sections)


def set_args(settings: Settings) -> list[str]:
    """``settings`` as ``--set section.field=JSON`` arguments."""
    out = []
    for section, fields in settings.items():
        for name, value in fields.items():
            out += ["--set", f"{section}.{name}={json.dumps(value)}"]
    return out


def spawn(argv: list[str], log: Path, env: dict[str, str], cwd: Path = REPO) -> subprocess.Popen:
    """Start ``argv`` (in the repository unless told), in a process group of its own, its output
    appended to ``log``."""
    with log.open("ab") as out:
        return subprocess.Popen(
            argv,
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            process_group=0,
        )


def ending(obj: T, end: Callable[[T], object]) -> Iterator[T]:
    """A fixture's body (``yield from ending(x, X.close)``): ``obj``, then ``end(obj)`` whatever happened."""
    try:
        yield obj
    finally:
        end(obj)


class Feeds:
    """What a client sees of a run: the learner's stats, every episode, heartbeat and summary."""

    def __init__(self) -> None:
        self.stats = Collector(codec.decode_stats)
        self.episodes = Collector(codec.decode_episode)
        self.beats = Collector(codec.decode_heartbeat)
        self.summaries = Collector(codec.decode_summary)
        self.entities: list[Any] = []

    def subscribe(
        self, session: zenoh.Session, run: str, more: dict[str, Callable[[Any], None]] | None = None
    ) -> None:
        """Subscribe the feeds on ``session``, and each key of ``more`` to its handler."""
        subs: dict[str, Callable[[Any], None]] = {
            keys.stats(run): self.stats,
            keys.episode_all(run): self.episodes,
        }
        subs |= {keys.heartbeat_all(run): self.beats, keys.summary(run): self.summaries, **(more or {})}
        # keep references: an entity is undeclared when its object goes away
        self.entities = [session.declare_subscriber(key, handler) for key, handler in subs.items()]

    def unsubscribe(self) -> None:
        for entity in self.entities:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self.entities = []

    def summary(self) -> dict[str, Any] | None:
        return self.summaries.latest()


class UpProcess:
    """One ``ncpdoom up`` at a time on one run directory: every process it starts is noted
    (:meth:`snapshot`), tagged in its environment, and checked gone by :meth:`close`."""

    wait_s = 120.0  # how long :meth:`wait` waits unless told
    grace_s = 5.0  # how long :meth:`close` gives what is left to go

    def __init__(self, base: Path) -> None:
        self.run_dir = base / "run"
        self.out = base / "up.out"
        self.tag = new_tag()
        self.endpoint = bus.free_tcp_endpoint()
        self.seen: list[psutil.Process] = []
        self.proc: subprocess.Popen | None = None

    def launch(self, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        """``ncpdoom up --router ENDPOINT --run-dir RUN_DIR ARGS``, its output in :attr:`out`."""
        assert self.proc is None or self.proc.poll() is not None, "one `up` at a time"
        argv = [sys.executable, "-m", "services.cli", "up", "--router", self.endpoint]
        argv += ["--run-dir", str(self.run_dir), *args]
        self.proc = spawn(argv, self.out, child_env(self.tag) if env is None else env)
        return self.proc

    def snapshot(self) -> list[psutil.Process]:
        """Note the processes `up` runs now; those processes."""
        assert self.proc is not None
        now = tree(self.proc.pid)
        self.seen += [p for p in now if p not in self.seen]
        return now

    def output(self) -> str:
        return self.out.read_text(errors="replace") if self.out.is_file() else ""

    def log(self, name: str) -> str:
        p = self.run_dir / "logs" / f"{name}.log"
        return p.read_text(errors="replace") if p.is_file() else ""

    def logs(self) -> str:
        parts = [f"--- up\n{self.output()[-3000:]}"]
        for p in sorted((self.run_dir / "logs").glob("*.log")):
            parts.append(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}")
        return "\n".join(parts)

    def wait(self, probe: Callable[[], T | None], what: str, timeout: float | None = None) -> T:
        """Poll ``probe`` until truthy, noting what `up` runs; fail at once if `up` ends."""

        def checked() -> T | None:
            assert self.proc is not None and self.proc.poll() is None, f"`up` ended\n{self.logs()}"
            self.snapshot()
            return probe()

        return wait_for(checked, what, self.wait_s if timeout is None else timeout, self.logs)

    def finish(self, timeout: float) -> int:
        """Wait for `up` to end by itself (noting what it runs meanwhile); its exit status."""
        assert self.proc is not None
        proc = self.proc

        def ended() -> bool:
            self.snapshot()
            return proc.poll() is not None

        wait_for(ended, "`up` to end by itself", timeout, self.logs)
        return proc.returncode

    def assert_clean(self, grace_s: float | None = None) -> None:
        grace = self.grace_s if grace_s is None else grace_s
        assert_all_gone(self.seen, str(self.run_dir), self.endpoint, tag=self.tag, grace_s=grace)

    def close(self) -> None:
        """Stop whatever is left (after a failed test), then check that nothing is."""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.snapshot()
            stop_tree(self.proc, sig=signal.SIGINT, timeout=60)
        for p in still_running(self.seen):
            with contextlib.suppress(psutil.Error, OSError):
                if p.status() == psutil.STATUS_STOPPED:
                    p.kill()  # an engine a failed test left stopped
                if os.getpgid(p.pid) == p.pid:
                    os.killpg(p.pid, signal.SIGKILL)  # with what it spawned
                else:
                    p.kill()
        self.assert_clean()


def blank_sequence(t: int, frame: int, state_size: int, *, first: bool, policy_version: int = 0) -> Sequence:
    """A sequence of ``t`` all-zero steps (every step real, none terminal), a zero recurrent state."""
    return Sequence(
        obs=np.zeros((t + 1, frame, frame), np.uint8),
        actions=np.zeros(t, np.uint8),
        rewards=np.zeros(t, np.float32),
        terminated=np.zeros(t, bool),
        truncated=np.zeros(t, bool),
        mask=np.ones(t, bool),
        state=np.zeros(state_size, np.float32),
        first=first,
        policy_version=policy_version,
    )


def tiny_learner_config(capacity: int, **learn: Any) -> Any:
    """A GRU learner on CPU with 4-step sequences (1 of burn-in), learning from the first one stored."""
    over = {"model.name": "gru", "replay.seq_len": 4, "replay.burn_in": 1, "replay.capacity": capacity}
    over |= {"replay.min_size": 1, **{f"learn.{k}": v for k, v in learn.items()}, "learn.device": "cpu"}
    return load_config(overrides=over, environ={})


def random_sequences(n: int, cfg: Any, state_size: int, seed: int = 0) -> list[Sequence]:
    """``n`` random mid-episode sequences of ``cfg``'s geometry, each adding seq_len - burn_in env steps."""
    t, f = cfg.replay.seq_len, cfg.env.frame_size
    rng = np.random.default_rng(seed)
    return [
        Sequence(
            obs=rng.integers(0, 255, (t + 1, f, f), dtype=np.uint8),
            actions=rng.integers(0, cfg.env.num_actions, t).astype(np.uint8),
            rewards=rng.normal(0, 0.1, t).astype(np.float32),
            terminated=np.zeros(t, bool),
            truncated=np.zeros(t, bool),
            mask=np.ones(t, bool),
            state=np.zeros(state_size, np.float32),
            first=False,  # each counts seq_len - burn_in = 3 new env steps
            policy_version=0,
        )
        for _ in range(n)
    ]


def load_script(path: Path) -> ModuleType:
    """A script of the repository that is not in a package (docs/**/*.py), imported by its path."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
