"""Checkpoints that survive crashes and refuse to run code: atomic writes, a digest, safe loading.

A checkpoint is one ``torch.save`` file holding plain data only (tensors, dicts, lists, numbers,
strings) and a sha256 digest of all of it. It is written to a temporary file in the target
directory, flushed and fsynced, then ``os.replace``d over the target, so a reader sees the old file
or the new one, never half of one. Loading uses ``torch.load(weights_only=True)``, which refuses
to import any class or call any function named in the pickle, then checks the layout and the
digest; every failure is a :class:`CheckpointError` naming the file and what is wrong.

Run layout: ``RUN_DIR/checkpoints/ckpt-<updates>.pt`` (the newest ``keep``) and ``latest.pt``, a
hard link to (or a copy of) the newest one, swapped in atomically. ``RUN_DIR/snapshots/ckpt-<updates>.pt``
(``learn.snapshot_every``): checkpoints of the same format at fixed update counts, never pruned nor
resumed from, for learning curves (:func:`save_snapshot`). ``RUN_DIR/published_version.json``
is the learner's high-water mark of published weight versions (:func:`save_version_mark`).

A write that fails (a full disk: ``ENOSPC``) raises ``OSError`` and leaves what was there: its temporary
file is removed, ``latest.pt`` still names the last complete checkpoint (:func:`describe_latest` says
which, for the log line) and a new numbered file that ``latest.pt`` could not be pointed at is removed
too. The version mark survives a full disk by overwriting its own block in place.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import pickle
import re
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, TypedDict, Unpack

import torch

from common import atomic

log = logging.getLogger(__name__)

FORMAT = "ncpdoom-checkpoint"
FORMAT_VERSION = 1
CHECKPOINT_DIR = "checkpoints"
SNAPSHOT_DIR = "snapshots"
LATEST = "latest.pt"
_CKPT_RE = re.compile(r"^ckpt-(\d+)\.pt$")
_CONTENT_KEYS = ("model_state", "target_state", "optimizer_state", "counters", "config")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, tampered with, or not a checkpoint of ours."""


class CheckpointMisfit(CheckpointError):
    """A sound checkpoint of another model (head, sizes) or scenario than the one configured."""


class CheckpointData(TypedDict):
    model_state: dict[str, Any]
    target_state: dict[str, Any]
    optimizer_state: dict[str, Any]
    counters: dict[str, Any]
    config: dict[str, Any]


def _feed(h: Any, x: Any, where: str) -> None:
    """Hash ``x`` canonically: type tags, lengths and dict keys in sorted order, tensors as raw bytes."""
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    elif isinstance(x, dict):
        h.update(f"D{len(x)}|".encode())
        for key in sorted(x, key=lambda k: (type(k).__name__, repr(k))):
            _feed(h, key, where)
            _feed(h, x[key], f"{where}.{key}")
    elif isinstance(x, list | tuple):
        h.update(f"L{len(x)}|".encode())
        for i, item in enumerate(x):
            _feed(h, item, f"{where}[{i}]")
    elif isinstance(x, str):
        data = x.encode()
        h.update(f"S{len(data)}|".encode() + data)
    elif isinstance(x, bool):
        h.update(b"B1" if x else b"B0")
    elif isinstance(x, int):
        h.update(f"I{x}|".encode())
    elif isinstance(x, float):
        h.update(f"F{x.hex()}|".encode())
    elif x is None:
        h.update(b"N")
    else:
        raise CheckpointError(f"{where}: a checkpoint holds plain data only, not {type(x).__name__}")


def digest(content: dict[str, Any]) -> str:
    """sha256 (hex) of a checkpoint's content, independent of pickling details."""
    h = hashlib.sha256()
    _feed(h, content, "checkpoint")
    return h.hexdigest()


def _os_error(exc: BaseException) -> OSError | None:
    """The OSError behind ``exc``: torch.save reports a full disk as a RuntimeError of its zip writer
    ("unexpected pos ...") raised while handling the OSError of the write."""
    seen: BaseException | None = exc
    for _ in range(8):
        if seen is None or isinstance(seen, OSError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def _atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """:func:`common.atomic.atomic_write` (durable), raising the disk's own error."""
    try:
        atomic.atomic_write(path, write)
    except Exception as exc:
        cause = _os_error(exc)
        if cause is not None and cause is not exc:
            raise cause from None  # the disk's error (ENOSPC), not the writer's confusion about it
        raise


def save_checkpoint(path: str | Path, **parts: Unpack[CheckpointData]) -> Path:
    """Write one checkpoint file atomically (the directory must exist); return its path. The parts are
    keyword arguments, each of :class:`CheckpointData` and nothing else."""
    if sorted(parts) != sorted(_CONTENT_KEYS):
        raise TypeError(f"a checkpoint is exactly {', '.join(_CONTENT_KEYS)}; got {', '.join(parts)}")
    path = Path(path)
    content: dict[str, Any] = {**parts, "counters": dict(parts["counters"]), "config": dict(parts["config"])}
    content = {k: content[k] for k in _CONTENT_KEYS}  # the digest covers them in this order
    payload = {"format": FORMAT, "version": FORMAT_VERSION, **content, "digest": digest(content)}
    _atomic_write(path, lambda f: torch.save(payload, f))
    return path


def load_checkpoint(path: str | Path) -> CheckpointData:
    """Load and verify a checkpoint (on the CPU); raise :class:`CheckpointError` on any problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file there")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # the pickle names a function or class: code, not data
        lines = [ln.strip() for ln in str(exc).splitlines() if "global" in ln.lower()]
        detail = (lines[0] if lines else str(exc).strip().split("\n")[0])[:300]
        raise CheckpointError(
            f"{path}: unsafe checkpoint refused: it asks to import or call code ({detail}); "
            "do not load it with weights_only=False"
        ) from None
    except Exception as exc:  # a truncated zip, flipped bytes, not a torch file at all, ...
        detail = str(exc).strip().split("\n")[0][:300]
        raise CheckpointError(
            f"{path}: unreadable checkpoint, truncated or damaged ({type(exc).__name__}: {detail})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an {FORMAT} file")
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {payload.get('version')!r}, this code reads {FORMAT_VERSION}"
        )
    missing = [k for k in (*_CONTENT_KEYS, "digest") if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: missing {', '.join(missing)}")
    for key in _CONTENT_KEYS:
        if not isinstance(payload[key], dict):
            raise CheckpointError(f"{path}: {key} must be a dict, got {type(payload[key]).__name__}")
    content = {k: payload[k] for k in _CONTENT_KEYS}
    if digest(content) != payload["digest"]:
        raise CheckpointError(f"{path}: digest mismatch: the file was modified or damaged after writing")
    return CheckpointData(
        model_state=content["model_state"],
        target_state=content["target_state"],
        optimizer_state=content["optimizer_state"],
        counters=content["counters"],
        config=content["config"],
    )


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """``ckpt-<updates>.pt`` files of a run, oldest (fewest updates) first."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def snapshot_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / SNAPSHOT_DIR


def snapshot_updates(path: Path) -> int | None:
    """The update count a ``ckpt-<updates>.pt`` file name states (None for another name)."""
    m = _CKPT_RE.match(path.name)
    return int(m.group(1)) if m else None


def list_snapshots(run_dir: str | Path) -> list[Path]:
    """``RUN_DIR/snapshots/ckpt-<updates>.pt`` files, fewest updates first."""
    d = snapshot_dir(run_dir)
    if not d.is_dir():
        return []
    found = [(n, p) for p in d.iterdir() if (n := snapshot_updates(p)) is not None]
    return [p for _, p in sorted(found)]


def save_snapshot(run_dir: str | Path, **parts: Unpack[CheckpointData]) -> Path:
    """Write ``RUN_DIR/snapshots/ckpt-<counters['updates']>.pt`` atomically (:func:`save_checkpoint`);
    nothing else in the folder is touched but a dead writer's temporary files."""
    counters = parts.get("counters", {})
    if "updates" not in counters:
        raise ValueError("counters must hold 'updates' (it names the file)")
    d = snapshot_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    atomic.remove_stale_temps(d)
    return save_checkpoint(d / f"ckpt-{int(counters['updates'])}.pt", **parts)


def save_run_checkpoint(run_dir: str | Path, *, keep: int = 3, **parts: Unpack[CheckpointData]) -> Path:
    """Write ``RUN_DIR/checkpoints/ckpt-<counters['updates']>.pt``, point ``latest.pt`` at it
    atomically and delete all but the newest ``keep`` numbered checkpoints; return the new path.

    One writer per run directory.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    counters = parts.get("counters", {})
    if "updates" not in counters:
        raise ValueError("counters must hold 'updates' (it names the file)")
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    atomic.remove_stale_temps(d)
    path = save_checkpoint(d / f"ckpt-{int(counters['updates'])}.pt", **parts)
    try:
        _point_latest(path)
    except BaseException:
        # latest.pt still names the previous checkpoint: drop the new one rather than leave a newer
        # numbered file than latest (and free its space for the next try).
        with contextlib.suppress(OSError):
            if not (d / LATEST).exists() or not os.path.samefile(d / LATEST, path):
                path.unlink()
        raise
    for old in list_checkpoints(run_dir)[:-keep]:
        if old != path:
            with contextlib.suppress(OSError):
                old.unlink()
    return path


def _point_latest(path: Path) -> None:
    latest = path.parent / LATEST
    with atomic.temporary(latest) as tmp:
        try:
            os.link(path, tmp)
        except OSError:  # no hard links here (some network/overlay filesystems): copy instead
            with open(path, "rb") as src, open(tmp, "wb") as dst:
                shutil.copyfileobj(src, dst)
                dst.flush()
                os.fsync(dst.fileno())
        os.replace(tmp, latest)
    atomic.fsync_dir(path.parent)


def save_json(path: str | Path, data: Any) -> None:
    """Write a JSON file atomically (e.g. the run's config.json): the old file or the new, never half."""
    text = json.dumps(data, indent=2) + "\n"
    _atomic_write(Path(path), lambda f: f.write(text.encode()))


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def disk_problem(exc: OSError) -> str:
    """What an OSError of a write says about the disk, in words for a log line."""
    if is_disk_full(exc):
        return f"the disk is full ({exc.strerror})"
    return exc.strerror or str(exc)


def describe_latest(run_dir: str | Path) -> str:
    """Which file ``latest.pt`` holds, and how old it is: "ckpt-120.pt (120 updates, written 65 s ago)".

    Read from the disk (the numbered file sharing latest.pt's inode), not remembered; "none" if there is
    no latest.pt, and whether it loads is not checked here (a full disk cannot have changed it).
    """
    latest = checkpoint_dir(run_dir) / LATEST
    try:
        st = latest.stat()
    except OSError:
        return f"none ({latest} does not exist)"
    age = max(0.0, time.time() - st.st_mtime)
    for p in list_checkpoints(run_dir)[::-1]:
        with contextlib.suppress(OSError):
            if os.path.samefile(p, latest):
                updates = int(_CKPT_RE.match(p.name).group(1))  # type: ignore[union-attr]
                return f"{latest} = {p.name} ({updates} updates, written {age:.0f} s ago)"
    return f"{latest} (written {age:.0f} s ago)"


def set_aside(path: Path) -> Path:
    """Rename a damaged checkpoint to ``NAME.corrupt-<UTC time>`` beside it (kept as evidence, never
    deleted; no longer read as a checkpoint) and return the new path."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
        n += 1
    os.replace(path, target)
    atomic.fsync_dir(path.parent)
    return target


def load_latest_checkpoint(
    run_dir: str | Path, *, set_aside_damaged: bool = False
) -> tuple[Path, CheckpointData] | None:
    """The newest loadable checkpoint of a run: ``latest.pt``, else the numbered ones newest first.

    None when the run has no checkpoint at all (a fresh start); :class:`CheckpointError` when there
    are checkpoints but none loads (resuming from scratch over a damaged run must be a decision).

    ``set_aside_damaged`` (the run's one writer only): once one loads, every newer one that did not is
    :func:`set_aside` (so later checkpoints, numbered from an older count, are not ranked below it) and
    ``latest.pt`` points at the one that loaded. When none loads nothing is moved, so every restart
    says the same.
    """
    d = checkpoint_dir(run_dir)
    candidates = [d / LATEST] if (d / LATEST).is_file() else []
    candidates += list_checkpoints(run_dir)[::-1]
    if not candidates:
        return None
    errors = []
    damaged = []
    for p in candidates:
        try:
            data = load_checkpoint(p)
        except CheckpointError as exc:
            if not set_aside_damaged:
                log.warning("skipping checkpoint: %s", exc)
            errors.append(str(exc))
            damaged.append((p, exc))
            continue
        if set_aside_damaged and damaged:
            _set_aside_all(damaged, p)
        return p, data
    raise CheckpointError(f"{d}: no loadable checkpoint:\n  " + "\n  ".join(errors))


def _set_aside_all(damaged: list[tuple[Path, CheckpointError]], good: Path) -> None:
    """:func:`set_aside` each of ``damaged`` (one log line each), then point latest.pt at ``good``."""
    for p, exc in damaged:
        try:
            moved = set_aside(p)
        except OSError as err:
            log.error("damaged checkpoint %s not moved aside (%s): %s", p, disk_problem(err), exc)
            continue
        log.error("damaged checkpoint moved to %s: %s; resuming from %s", moved.name, exc, good)
    if good.name != LATEST:
        try:
            _point_latest(good)
        except OSError as err:
            log.warning(
                "%s not pointed at %s (%s): the next checkpoint does it", LATEST, good, disk_problem(err)
            )


# ------------------------------------------------------------------------------------------- scenario


def scenario_of_config(config: Any) -> str:
    """The scenario a stored config (config.json, a checkpoint's) names; a config without one is
    basic's (the only scenario such a config can have been trained on)."""
    env = config.get("env") if isinstance(config, dict) else None
    scenario = env.get("scenario", "basic") if isinstance(env, dict) else "basic"
    if not isinstance(scenario, str):
        raise CheckpointError(f"bad scenario in a stored config: {scenario!r}")
    return scenario


def checkpoint_scenario(data: CheckpointData) -> tuple[str, int]:
    """(scenario, num_actions) a checkpoint was trained on, as ``counters`` records them; a checkpoint
    whose counters hold neither is basic's, with its 3 actions."""
    counters = data["counters"]
    scenario = counters.get("scenario", scenario_of_config(data["config"]))
    num_actions = counters.get("num_actions", 3 if scenario == "basic" else None)
    if not isinstance(scenario, str) or not (isinstance(num_actions, int) or num_actions is None):
        raise CheckpointError(f"bad scenario record: {scenario!r}, {num_actions!r} actions")
    return scenario, num_actions if num_actions is not None else -1


def check_scenario(path: str | Path, data: CheckpointData, scenario: str, doing: str) -> None:
    """:class:`CheckpointMisfit` unless the checkpoint at ``path`` was trained on ``scenario``; ``doing``:
    "evaluate", "resume", ... (for the message)."""
    trained, num_actions = checkpoint_scenario(data)
    if trained != scenario:
        raise CheckpointMisfit(
            f"{path}: trained on scenario {trained} ({num_actions} actions); refusing to {doing} it on "
            f"{scenario} (use --scenario {trained}, or another run directory)"
        )


def _model_fields(config: Any) -> dict[str, Any]:
    """The stored config's fields that shape the network: ``model.*`` and ``env.frame_size``."""
    out: dict[str, Any] = {}
    if isinstance(config, dict):
        model, env = config.get("model"), config.get("env")
        if isinstance(model, dict):
            out |= {f"model.{k}": v for k, v in model.items()}
        if isinstance(env, dict) and "frame_size" in env:
            out["env.frame_size"] = env["frame_size"]
    return out


def check_fits(
    path: str | Path, data: CheckpointData, expected: dict[str, Any], configured: Any, doing: str
) -> None:
    """:class:`CheckpointMisfit` (one line naming both models) unless the checkpoint's weights have the
    names and shapes of ``expected`` (the configured model's ``state_dict()``); ``configured``: the
    config as a dict (``Config.to_dict()``); ``doing``: "resume", "evaluate", ... (for the message)."""
    stored = data["model_state"]

    def shape(x: Any) -> tuple[int, ...] | None:
        return tuple(x.shape) if isinstance(x, torch.Tensor) else None

    missing = [k for k in expected if k not in stored]
    unexpected = [k for k in stored if k not in expected]
    reshaped = [k for k in expected if k in stored and shape(stored[k]) != shape(expected[k])]
    if not (missing or unexpected or reshaped):
        return
    theirs, ours = _model_fields(data["config"]), _model_fields(configured)
    differ = [k for k in ours if k in theirs and theirs[k] != ours[k]]

    def described(fields: dict[str, Any]) -> str:
        name = fields.get("model.name")
        text = f"model {name}" if isinstance(name, str) else "a model its config does not name"
        sizes = [f"{k} {json.dumps(fields[k])}" for k in differ if k != "model.name"]
        return f"{text} ({', '.join(sizes)})" if sizes else text

    if differ:
        hint = " ".join(f"--set {k}={json.dumps(theirs[k])}" for k in differ)
        detail = ""
    else:
        hint = "the config it was trained with"
        detail = f" ({len(missing)} weights missing, {len(unexpected)} unexpected, {len(reshaped)} reshaped)"
    raise CheckpointMisfit(
        f"{path}: a checkpoint of {described(theirs)}, configured: {described(ours)}{detail}; refusing to "
        f"{doing} it (use {hint}, or another run directory)"
    )


# ------------------------------------------------------------------------ published-version high-water mark

VERSION_MARK = "published_version.json"


MARK_BYTES = 96  # every mark is padded to this size, so an in-place rewrite needs no new disk block
_mark_failing: dict[Path, int] = {}  # mark path -> writes failed in a row (one log line per state change)


def _mark_text(version: int) -> bytes:
    text = json.dumps({"policy_version": int(version), "time": round(time.time(), 3)})
    return (text + " " * max(0, MARK_BYTES - 1 - len(text)) + "\n").encode()


def save_version_mark(run_dir: str | Path, version: int) -> bool:
    """Record that weights ``version`` are about to be published (call it before the put); True if done.

    A learner resumed from a checkpoint continues above this mark, so no actor ever sees a version go
    backwards nor ignores new weights as "not newer" (the learner may publish many versions between two
    checkpoints). Written to a temporary file and renamed over the mark; not fsynced: it survives the
    process being killed (the page cache outlives it), a power loss may leave an older mark. When that
    fails (a full disk has no block for the temporary file), the existing mark is overwritten in place:
    one write of :data:`MARK_BYTES` into the block it already has. Never raises for the disk: if both
    fail it logs (once, and again when writes work again) and returns False, and the caller publishes
    anyway (a restart before the disk has room may then reuse versions).
    """
    path = Path(run_dir) / VERSION_MARK
    data = _mark_text(version)
    try:
        atomic.write_bytes_atomic(path, data, durable=False)
    except OSError as exc:
        return _rewrite_mark_in_place(path, data, version, exc)
    if path in _mark_failing:
        del _mark_failing[path]
        log.info("%s written normally again (version %d)", path, version)
    return True


def _rewrite_mark_in_place(path: Path, data: bytes, version: int, first: OSError) -> bool:
    failed = _mark_failing.get(path)
    try:
        with open(path, "r+b") as f:  # no O_CREAT: only a mark that exists has its block
            f.write(data)
            f.truncate(len(data))
    except OSError as exc:
        _mark_failing[path] = (failed or 0) + 1
        if not failed:
            log.error(
                "%s not written (%s): weights %d are published anyway; if this learner restarts before "
                "the mark can be written, it may publish versions its actors already ran",
                path,
                disk_problem(first if is_disk_full(first) else exc),
                version,
            )
        return False
    if failed is None or failed > 0:
        log.warning("%s: %s; the mark is rewritten in place (version %d)", path, disk_problem(first), version)
    _mark_failing[path] = 0
    return True


def load_version_mark(run_dir: str | Path) -> int:
    """The highest weights version a learner of this run published (0: none, or no readable mark)."""
    path = Path(run_dir) / VERSION_MARK
    try:
        value = json.loads(path.read_text())["policy_version"]
    except FileNotFoundError:
        return 0
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("%s unreadable (%s): resuming from the checkpoint's version alone", path, exc)
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        log.warning("%s holds %r, not a version: ignored", path, value)
        return 0
    return value
