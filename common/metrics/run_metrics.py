"""The monitor's figures, kept apart from any transport: rolling episode windows, process presence,
environment-step accounting, and the summary dict (the contract other tools read, see docs/keys.md).

Everything takes ``now`` (unix seconds, the wall clock of :func:`common.clock.wall`: display figures)
and ``mono`` (monotonic seconds: every age that judges liveness, and rates) explicitly where time
matters, so tests can drive both clocks; given ``now`` alone, ``mono`` follows it (one timeline). A step
of the wall clock therefore never makes a process look hung or gone.
Also here: the ``episodes.csv`` writer and reader (a restarted monitor rebuilds its windows from it)
and the atomic ``summary.json`` writer.
"""

from __future__ import annotations

import csv
import gzip
import logging
import math
import os
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict, Unpack

import msgspec

from common import atomic, clock
from common.wire import codec, schema
from common.wire.keys import ROLE_ACTOR, ROLE_LEARNER, ROLE_MONITOR
from common.wire.schema import (
    ActorFigures,
    EpisodeRecord,
    Heartbeat,
    LearnerFigures,
    LearnerStats,
    ModeFigures,
    MonitorFigures,
    Summary,
)

log = logging.getLogger(__name__)

MODES = ("train", "eval")
MAX_PROCESSES = 1024  # presence entries kept; the longest-gone ones are forgotten first


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


class EpisodeWindow:
    """The last ``size`` finished episodes of one mode; aborted episodes are counted apart."""

    def __init__(self, size: int = 100) -> None:
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        self.size = size
        self.total = 0  # finished (not aborted) episodes ever seen
        self.aborted = 0
        self._window: deque[EpisodeRecord] = deque(maxlen=size)

    def add(self, record: EpisodeRecord) -> None:
        if record.aborted:
            self.aborted += 1
            return
        self.total += 1
        self._window.append(record)

    def figures(self) -> ModeFigures:
        w = list(self._window)
        scores = [r.score for r in w]
        mean_score = _mean(scores)
        std = None  # the sample std (ddof 1), as eval and compare give it: none below two episodes
        if mean_score is not None and len(scores) > 1:
            std = math.sqrt(sum((x - mean_score) ** 2 for x in scores) / (len(scores) - 1))
        return ModeFigures(
            episodes=self.total,
            aborted=self.aborted,
            window_episodes=len(w),
            window_full=len(w) == self.size,
            success_rate=_mean([1.0 if r.success else 0.0 for r in w]),
            mean_steps=_mean([float(r.steps) for r in w]),
            mean_tics=_mean([float(r.tics) for r in w]),
            mean_score=mean_score,
            std_score=std,
            min_policy_version=min((r.policy_version for r in w), default=None),
            max_policy_version=max((r.policy_version for r in w), default=None),
            mean_kills=_mean([float(r.kills) for r in w]),
            mean_health=_mean([r.health for r in w]),
        )


def _clocks(now: float | None, mono: float | None) -> tuple[float, float]:
    """``(wall, monotonic)``: the ones given, else the clocks; ``now`` alone sets both (one timeline)."""
    if now is None:
        return clock.wall(), time.monotonic() if mono is None else mono
    return now, now if mono is None else mono


class RateMeter:
    """Rate of a cumulative counter over the last ``horizon_s`` seconds."""

    def __init__(self, horizon_s: float = 10.0) -> None:
        self.horizon_s = horizon_s
        self._points: deque[tuple[float, float]] = deque()

    def add(self, now: float, value: float) -> None:
        self._points.append((now, value))
        while len(self._points) > 2 and now - self._points[1][0] >= self.horizon_s:
            self._points.popleft()

    def rate(self) -> float:
        if len(self._points) < 2:
            return 0.0
        (t0, v0), (t1, v1) = self._points[0], self._points[-1]
        return max(0.0, (v1 - v0) / (t1 - t0)) if t1 > t0 else 0.0


@dataclass
class ProcessState:
    """What the monitor knows of one process (role/id), from its token, heartbeats and episodes.

    Its heartbeat figures are its last :class:`~common.wire.schema.Heartbeat` itself (``beat``), not
    copies."""

    role: str
    id: str
    token: bool = False  # its liveliness token is present
    last_seen: float | None = None  # unix time of its last token change, heartbeat or episode
    last_beat: float | None = None  # monotonic time (monitor's) its last heartbeat was received
    episodes: int = 0  # episodes the monitor got from it (not its heartbeat's count)
    policy_version: int | None = None  # from its last heartbeat or episode
    beat: Heartbeat | None = None  # its last heartbeat (steps_per_s zeroed once its token is gone)
    _steps_base: int = 0  # heartbeat steps of earlier incarnations (a restart resets the counter)

    @property
    def beat_steps(self) -> int:
        return self._steps_base + (self.beat.env_steps if self.beat else 0)

    @property
    def steps_per_s(self) -> float:
        return self.beat.steps_per_s if self.beat else 0.0

    def state(self, mono: float, stale_after_s: float) -> str:
        """'alive', 'hung' (token held, heartbeats stopped) or 'gone' (no token); ``mono``: monotonic."""
        if not self.token:
            return "gone"
        if self.last_beat is not None and mono - self.last_beat > stale_after_s:
            return "hung"
        return "alive"


class MonitorCounts(TypedDict, total=False):
    """The monitor's own counts of what it refused or dropped, passed into a summary."""

    rejected_messages: int
    dropped_messages: int
    reject_reasons: dict[str, int] | None
    drop_reasons: dict[str, int] | None


class RunMetrics:
    """Rolling figures of one run, fed with decoded messages; :meth:`build_summary` is the output."""

    def __init__(
        self,
        run: str,
        window: int = 100,
        *,
        stale_after_s: float = 10.0,
        start_time: float | None = None,
        start_mono: float | None = None,
        scenario: str = "basic",
    ) -> None:
        self.run = run
        self.scenario = scenario
        self.window = window
        self.stale_after_s = stale_after_s
        self.start_time, self.start_mono = _clocks(start_time, start_mono)
        self.windows = {m: EpisodeWindow(window) for m in MODES}
        self.processes: dict[tuple[str, str], ProcessState] = {}
        self.learner: LearnerStats | None = None
        self.learner_seen: float | None = None
        self.episode_steps = 0  # steps of every episode seen, aborted ones and restored ones included
        self.restored_episodes = 0
        self._restored_steps = 0
        self._restored_per_actor: dict[str, int] = {}
        self._rate = RateMeter()

    # ------------------------------------------------------------------ inputs

    def _proc(self, role: str, id: str) -> ProcessState:
        key = (role, id)
        p = self.processes.get(key)
        if p is None:
            if len(self.processes) >= MAX_PROCESSES:
                gone = [k for k, v in self.processes.items() if not v.token]
                oldest = min(gone or self.processes, key=lambda k: self.processes[k].last_seen or 0.0)
                del self.processes[oldest]
            p = self.processes[key] = ProcessState(role, id)
            p.episodes = self._restored_per_actor.get(id, 0) if role == ROLE_ACTOR else 0
        return p

    def add_episode(self, record: EpisodeRecord, now: float | None = None) -> None:
        now = clock.wall() if now is None else now
        self.windows[record.mode].add(record)
        self.episode_steps += record.steps
        p = self._proc(ROLE_ACTOR, record.actor)
        p.episodes += 1
        p.last_seen = now
        p.policy_version = record.policy_version

    def add_heartbeat(self, beat: Heartbeat, now: float | None = None, mono: float | None = None) -> None:
        now, mono = _clocks(now, mono)
        p = self._proc(beat.role, beat.id)
        if p.beat is not None and beat.env_steps < p.beat.env_steps:
            p._steps_base += p.beat.env_steps  # the process restarted under the same id
        p.beat = beat
        p.policy_version = beat.policy_version
        p.last_seen, p.last_beat = now, mono

    def add_stats(self, stats: LearnerStats, now: float | None = None) -> None:
        self.learner = stats
        self.learner_seen = clock.wall() if now is None else now

    def set_alive(self, role: str, id: str, alive: bool, now: float | None = None) -> None:
        now = clock.wall() if now is None else now
        p = self._proc(role, id)
        p.token = alive
        p.last_seen = now
        if alive:
            p.last_beat = None  # a new incarnation: no heartbeat from it yet
        elif p.beat is not None:
            p.beat = msgspec.structs.replace(p.beat, steps_per_s=0.0)

    def restore(self, records: Iterable[EpisodeRecord]) -> int:
        """Rebuild the windows and totals from an earlier monitor's episodes.csv; returns the count."""
        n = 0
        for r in records:
            self.windows[r.mode].add(r)
            self.episode_steps += r.steps
            self._restored_steps += r.steps
            self._restored_per_actor[r.actor] = self._restored_per_actor.get(r.actor, 0) + 1
            n += 1
        self.restored_episodes += n
        return n

    # ------------------------------------------------------------------ output

    def env_steps(self) -> int:
        """Environment steps of the run: heartbeats count steps still inside unfinished episodes."""
        beats = sum(p.beat_steps for p in self.processes.values() if p.role == ROLE_ACTOR)
        return max(self.episode_steps, self._restored_steps + beats)

    def build_summary(
        self, now: float | None = None, *, mono: float | None = None, **counts: Unpack[MonitorCounts]
    ) -> dict[str, Any]:
        """The summary dict (:meth:`summary` as plain JSON values, in its fields' order)."""
        builtins: dict[str, Any] = msgspec.to_builtins(self.summary(now, mono=mono, **counts))
        return builtins

    def summary(
        self,
        now: float | None = None,
        *,
        mono: float | None = None,
        rejected_messages: int = 0,
        dropped_messages: int = 0,
        reject_reasons: dict[str, int] | None = None,
        drop_reasons: dict[str, int] | None = None,
    ) -> Summary:
        """The summary; ``rejected_messages``/``dropped_messages`` are the monitor's own counts."""
        now, mono = _clocks(now, mono)
        steps = self.env_steps()
        self._rate.add(mono, steps)
        actors: dict[str, ActorFigures] = {}
        alive: dict[str, int] = {}
        for (role, id), p in sorted(self.processes.items()):
            st = p.state(mono, self.stale_after_s)
            alive[role] = alive.get(role, 0) + (st == "alive")
            if role == ROLE_ACTOR:
                beat = p.beat
                actors[id] = ActorFigures(
                    alive=st == "alive",
                    state=st,  # type: ignore[arg-type]
                    episodes=p.episodes,
                    env_steps=p.beat_steps,
                    steps_per_s=p.steps_per_s if st == "alive" else 0.0,
                    policy_version=p.policy_version,
                    last_seen=p.last_seen,
                    buffered_sequences=beat.buffered if beat else 0,
                    dropped_sequences=beat.dropped if beat else 0,
                    rejected_messages=beat.rejected_messages if beat else 0,
                    held=bool(beat and beat.held) and st == "alive",
                )
        # Malformed messages refused, by the role that refused them: the monitor's and the learner's own
        # counts, and what the other processes (actors, infer) report in their heartbeats.
        s = self.learner
        rejected = {ROLE_MONITOR: rejected_messages, ROLE_LEARNER: s.rejected_messages if s else 0}
        for (role, _), p in sorted(self.processes.items()):
            if role not in (ROLE_MONITOR, ROLE_LEARNER):
                rejected[role] = rejected.get(role, 0) + (p.beat.rejected_messages if p.beat else 0)
        beating = [a for a in actors.values() if a.alive and a.steps_per_s > 0]
        steps_per_s = sum(a.steps_per_s for a in beating) if beating else self._rate.rate()
        learner_alive = any(
            p.state(mono, self.stale_after_s) == "alive"
            for (r, _), p in self.processes.items()
            if r == ROLE_LEARNER
        )
        # Every stats figure the summary repeats, by name (null before the first stats).
        copied = {f: getattr(s, f) if s else None for f in _LEARNER_COPIED}
        learner = LearnerFigures(alive=learner_alive, last_seen=self.learner_seen, **copied)
        return Summary(
            run=self.run,
            time=now,
            uptime_s=max(0.0, mono - self.start_mono),
            window=self.window,
            train=self.windows["train"].figures(),
            eval=self.windows["eval"].figures(),
            env_steps=steps,
            env_steps_per_s=steps_per_s,
            learner=learner,
            actors_alive=alive.get(ROLE_ACTOR, 0),
            alive=alive,
            actors=actors,
            policy_lag=s.policy_lag if s else None,
            rejected_messages=sum(rejected.values()),
            rejected_by_role=rejected,
            dropped_messages=dropped_messages + (s.dropped_messages if s else 0),
            monitor=MonitorFigures(
                rejected_messages=rejected_messages,
                dropped_messages=dropped_messages,
                reject_reasons=dict(reject_reasons or {}),
                restored_episodes=self.restored_episodes,
                drop_reasons=dict(drop_reasons or {}),
            ),
            scenario=self.scenario,
        )


# The summary's learner figures that are the last stats' own (the rest: alive, last_seen).
_LEARNER_COPIED = tuple(f for f in schema.field_names(LearnerFigures) if f not in ("alive", "last_seen"))


def build_summary(metrics: RunMetrics, now: float | None = None, **counts: Any) -> dict[str, Any]:
    """Function form of :meth:`RunMetrics.build_summary`."""
    return metrics.build_summary(now, **counts)


def score_decimals(scale: float) -> int:
    """Decimals that show game scores whose largest magnitude is ``scale``: 1 from 10 up (basic's ~80,
    health_gathering's ~1,000), 2 from 1, 3 below (my_way_home's lie within [-0.21, 1])."""
    scale = abs(scale)
    return 1 if scale >= 10 or not math.isfinite(scale) else 2 if scale >= 1 else 3


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _pct(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def format_line(summary: Summary | Mapping[str, Any]) -> str:
    """One compact line a person can follow in a terminal (a summary dict is checked by the model first:
    WireError if it is not a whole summary)."""
    s = summary if isinstance(summary, Summary) else codec.summary_model(summary)
    tr, ev, ln = s.train, s.eval, s.learner

    def game(w: Any) -> str:  # beyond basic (one monster: kills = success), kills and health matter
        if s.scenario == "basic":
            return ""
        return f" kills {_fmt(w.mean_kills, '.1f')} hp {_fmt(w.mean_health, '.0f')}"

    return (
        f"[{s.uptime_s:6.0f}s] steps {s.env_steps:,} ({_fmt(s.env_steps_per_s, ',.0f')}/s)"
        f" | train {tr.episodes} ep succ {_fmt(tr.success_rate, '.2f')}"
        f" score {_fmt(tr.mean_score, '.1f')}{game(tr)}"
        f" | eval {ev.window_episodes}/{s.window} succ {_fmt(ev.success_rate, '.2f')}"
        f" score {_fmt(ev.mean_score, '.1f')}{game(ev)}"
        f" | learner upd {_fmt(ln.updates, ',')} ({_fmt(ln.updates_per_s, '.1f')}/s)"
        f" v{_fmt(ln.policy_version, 'd')} loss {_fmt(ln.loss, '.4f')}"
        f" lag {_fmt(s.policy_lag, '.1f')}"
        f" ratio {_fmt(ln.replay_ratio, '.1f')}/{_fmt(ln.replay_ratio_target, 'g')}"
        f" held {_fmt(_pct(ln.held_share), '.0f')}%"
        f" | actors {s.actors_alive} | rej {s.rejected_messages}"
        f" drop {s.dropped_messages}"
    )


# --------------------------------------------------------------------------------------------- files

CSV_COLUMNS: tuple[str, ...] = schema.field_names(EpisodeRecord)
_COLUMN_TYPES = schema.field_types(EpisodeRecord)  # column -> bool, int, float or str (mode: str)


def _parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "1"):
        return True
    if t in ("false", "0"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def _parse_row(row: dict[str, str]) -> EpisodeRecord:
    values: dict[str, Any] = {}
    for col in CSV_COLUMNS:
        text = row.get(col)
        if text is None and col in EpisodeRecord.added:
            continue  # a file without this added column: its default (kills 0, basic, ...)
        if text is None:
            raise ValueError(f"missing column {col}")
        kind = _COLUMN_TYPES[col]
        if kind is bool:
            values[col] = _parse_bool(text)
        elif kind is int or kind is float:
            values[col] = kind(text)
        else:
            values[col] = text
    return codec.episode_from_dict(values)


def read_episodes_csv(path: str | Path) -> tuple[list[EpisodeRecord], int]:
    """(records, rows skipped as malformed) of an episodes.csv, or of its gzip copy ``episodes.csv.gz``
    (what docs/results commits) where the plain file is missing; neither gives ([], 0)."""
    p = Path(path)
    packed = p.with_name(p.name + ".gz")
    if not p.is_file() and not packed.is_file():
        return [], 0
    records, bad = [], 0
    opened = p.open(newline="") if p.is_file() else gzip.open(packed, "rt", newline="")  # noqa: SIM115
    with opened as f:
        for row in csv.DictReader(f):
            try:
                records.append(_parse_row(row))
            except (ValueError, TypeError):
                bad += 1  # a torn last line after a crash, or a hand edit
    return records, bad


class EpisodeCsv:
    """Appends one row per episode to episodes.csv, flushed per row (a crash loses at most a line)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                header = next(csv.reader(f), None)
            if header is None or tuple(header) != CSV_COLUMNS:
                aside = self.path.with_name(f"{self.path.name}.{int(time.time())}.old")
                log.warning("%s has other columns (%s): moved aside to %s", self.path, header, aside)
                self.path.rename(aside)
        new = not self.path.is_file() or self.path.stat().st_size == 0
        if not new:
            with self.path.open("rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
        self._file = self.path.open("a", newline="")
        self._writer = csv.writer(self._file)
        if new:
            self._writer.writerow(CSV_COLUMNS)
        elif torn:
            self._file.write("\r\n")  # end a line torn by a crash, so the next row stands alone
        self._file.flush()

    def append(self, record: EpisodeRecord) -> None:
        self._writer.writerow([getattr(record, c) for c in CSV_COLUMNS])
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeCsv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write via a temporary file and rename, so a reader never sees half a file (not fsynced: this is
    for files rewritten every second or so, see :mod:`common.atomic`)."""
    atomic.write_text_atomic(path, text, durable=False)


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """summary.json: the same JSON as published on the summary key, indented."""
    write_text_atomic(path, codec.summary_json(summary, indent=2) + "\n")
