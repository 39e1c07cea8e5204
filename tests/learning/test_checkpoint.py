"""Checkpoints: round trip, run layout, and refusal of truncated, tampered and malicious files."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import smallfs
import torch
from torch import nn

from common.config import Config, LearnConfig
from common.learning.checkpoint import (
    FORMAT,
    LATEST,
    CheckpointError,
    checkpoint_dir,
    list_checkpoints,
    load_checkpoint,
    load_latest_checkpoint,
    save_checkpoint,
    save_run_checkpoint,
)
from common.learning.drqn import DRQNLearner
from common.learning.replay import Batch

REPO = Path(__file__).resolve().parents[2]


class TinyNet(nn.Module):
    """Mean pixel -> GRU(4) -> Linear, with the RecurrentQNet interface."""

    num_actions = 3
    state_size = 4

    def __init__(self) -> None:
        super().__init__()
        self.rnn = nn.GRU(1, 4, batch_first=True)
        self.readout = nn.Linear(4, 3)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.zeros(batch_size, 4, device=device)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.float().mean(dim=(2, 3), keepdim=False).unsqueeze(-1) / 255.0
        out, h = self.rnn(x, state.unsqueeze(0).contiguous())
        return self.readout(out), h[0]


def batch(seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    b, t = 3, 4
    return Batch(
        obs=torch.randint(0, 256, (b, t + 1, 3, 3), dtype=torch.uint8, generator=g),
        actions=torch.randint(0, 3, (b, t), generator=g),
        rewards=torch.randn(b, t, generator=g),
        terminated=torch.zeros(b, t, dtype=torch.bool),
        truncated=torch.zeros(b, t, dtype=torch.bool),
        mask=torch.ones(b, t, dtype=torch.bool),
        state=torch.zeros(b, 4),
        first=torch.tensor([True, False, False]),
        weights=torch.ones(b),
        indices=torch.arange(b),
    )


def small_state(updates: int, value: float = 1.0) -> dict:
    return {
        "model_state": {"w": torch.full((3, 3), value), "b": torch.arange(4)},
        "target_state": {"w": torch.zeros(3, 3)},
        "optimizer_state": {"state": {0: {"step": torch.tensor(5.0)}}, "param_groups": [{"lr": 1e-3}]},
        "counters": {"updates": updates, "env_steps": 10 * updates},
        "config": {"learn": {"lr": 1e-3, "double_dqn": True, "note": None}},
    }


def test_learner_round_trip_counters_continue(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = LearnConfig(target_period=2)
    a = DRQNLearner(TinyNet(), cfg, burn_in=1)
    for s in range(3):
        a.update(batch(s))
    path = save_run_checkpoint(tmp_path, **a.state_dict(), config=Config().to_dict())
    assert path == tmp_path / "checkpoints" / "ckpt-3.pt"
    found = load_latest_checkpoint(tmp_path)
    assert found is not None
    where, data = found
    assert where.name == LATEST
    assert data["counters"] == {"updates": 3, "skipped_updates": 0}
    assert data["config"] == Config().to_dict()
    b = DRQNLearner(TinyNet(), cfg, burn_in=1)
    b.load_state_dict(data)
    assert b.updates == 3
    out_a, out_b = a.update(batch(7)), b.update(batch(7))
    assert b.updates == 4 and out_a["loss"] == out_b["loss"]
    for p, q in zip(a.online.parameters(), b.online.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    for p, q in zip(a.target.parameters(), b.target.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_run_layout_keeps_the_last_k_and_latest(tmp_path: Path) -> None:
    for u in (1, 2, 10, 11, 30):
        save_run_checkpoint(tmp_path, **small_state(u, value=float(u)), keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt-11.pt", "ckpt-30.pt"]
    assert sorted(p.name for p in checkpoint_dir(tmp_path).iterdir()) == ["ckpt-11.pt", "ckpt-30.pt", LATEST]
    latest = load_checkpoint(checkpoint_dir(tmp_path) / LATEST)
    assert latest["counters"]["updates"] == 30
    assert latest["model_state"]["w"][0, 0].item() == 30.0
    assert latest["optimizer_state"]["state"][0]["step"].item() == 5.0


def test_load_latest_on_a_fresh_run_and_fallback(tmp_path: Path) -> None:
    assert load_latest_checkpoint(tmp_path) is None
    save_run_checkpoint(tmp_path, **small_state(1))
    save_run_checkpoint(tmp_path, **small_state(2))
    d = checkpoint_dir(tmp_path)
    # Damage latest.pt and the newest numbered file (unlink first: latest is a hard link).
    for name in (LATEST, "ckpt-2.pt"):
        (d / name).unlink()
        (d / name).write_bytes(b"PK\x03\x04 not really a zip")
    found = load_latest_checkpoint(tmp_path)
    assert found is not None
    where, data = found
    assert where.name == "ckpt-1.pt" and data["counters"]["updates"] == 1
    (d / "ckpt-1.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="no loadable checkpoint"):
        load_latest_checkpoint(tmp_path)


def test_missing_truncated_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "nope.pt")
    path = save_checkpoint(tmp_path / "c.pt", **small_state(1))
    data = path.read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 1):
        (tmp_path / "cut.pt").write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match="unreadable checkpoint, truncated or damaged"):
            load_checkpoint(tmp_path / "cut.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=f"not an {FORMAT} file"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_flipped_bytes_are_refused(tmp_path: Path) -> None:
    state = small_state(1)
    pattern = bytes(range(256))
    state["model_state"]["w"] = torch.frombuffer(bytearray(pattern * 4), dtype=torch.uint8)
    path = save_checkpoint(tmp_path / "c.pt", **state)
    data = bytearray(path.read_bytes())
    at = data.find(pattern)
    assert at > 0
    data[at + 100] ^= 0xFF  # inside the tensor's bytes
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


@pytest.mark.parametrize("field", ["tensor", "counter", "config"])
def test_tampered_content_fails_the_digest(tmp_path: Path, field: str) -> None:
    path = save_checkpoint(tmp_path / "c.pt", **small_state(1))
    payload = torch.load(path, weights_only=True)
    if field == "tensor":
        payload["model_state"]["w"][1, 1] += 1e-3
    elif field == "counter":
        payload["counters"]["updates"] = 999
    else:
        payload["config"]["learn"]["lr"] = 1.0
    torch.save(payload, path)  # a well-formed file whose content no longer matches its digest
    with pytest.raises(CheckpointError, match="digest mismatch"):
        load_checkpoint(path)


class Evil:
    """Unpickling this runs a shell command: what a malicious checkpoint would carry."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("container", ["torch-zip", "raw-pickle"])
def test_malicious_pickle_is_refused_and_not_run(tmp_path: Path, container: str) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    if container == "torch-zip":
        torch.save({"format": FORMAT, "model_state": Evil(marker)}, path)
    else:
        with open(path, "wb") as f:
            pickle.dump({"format": FORMAT, "model_state": Evil(marker)}, f, protocol=2)
    assert b"system" in path.read_bytes()
    with pytest.raises(CheckpointError, match=r"unsafe checkpoint refused: .*system"):
        load_checkpoint(path)
    assert not marker.exists()


def test_only_plain_data_can_be_saved(tmp_path: Path) -> None:
    state = small_state(1)
    state["counters"]["bad"] = object()
    with pytest.raises(CheckpointError, match=r"checkpoint.counters.bad: .* not object"):
        save_checkpoint(tmp_path / "c.pt", **state)
    assert list(tmp_path.iterdir()) == []


KILL_MID_WRITE = textwrap.dedent(
    """
    import io, os, signal, sys
    import torch
    import common.learning.checkpoint as ck

    real_save = torch.save

    def half_save(obj, f):  # write half the file, then die as if the power went
        buf = io.BytesIO()
        real_save(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    def die(*args):
        os.kill(os.getpid(), signal.SIGKILL)

    if sys.argv[2] == "partial":
        torch.save = half_save
    else:  # the temp file is complete but never moved into place
        os.replace = die
    ck.save_run_checkpoint(sys.argv[1], model_state={"w": torch.full((5000,), 2.0)}, target_state={},
                           optimizer_state={}, counters={"updates": 2}, config={})
    """
)


@pytest.mark.parametrize("mode", ["partial", "before-replace"])
def test_killed_writer_leaves_the_previous_latest_loadable(tmp_path: Path, mode: str) -> None:
    save_run_checkpoint(tmp_path, **small_state(1))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", KILL_MID_WRITE, str(tmp_path), mode],
        cwd=REPO,
        env=env,
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    d = checkpoint_dir(tmp_path)
    leftovers = [p.name for p in d.iterdir() if ".tmp-" in p.name]
    assert len(leftovers) == 1 and leftovers[0].startswith(".ckpt-2.pt.tmp-")
    assert not (d / "ckpt-2.pt").exists()
    found = load_latest_checkpoint(tmp_path)
    assert found is not None
    where, data = found
    assert where.name == LATEST and data["counters"]["updates"] == 1
    # The next save (by a live writer) removes the dead writer's temp file.
    save_run_checkpoint(tmp_path, **small_state(3))
    assert sorted(p.name for p in d.iterdir()) == ["ckpt-1.pt", "ckpt-3.pt", LATEST]
    assert load_checkpoint(d / LATEST)["counters"]["updates"] == 3


# ------------------------------------------------------------------------------ a real full filesystem

FULL_DISK = textwrap.dedent(
    """
    import errno, json, os, sys
    from pathlib import Path
    import torch
    import common.learning.checkpoint as ck
    sys.path.insert(0, os.path.join(os.getcwd(), "tests"))
    import smallfs

    run = Path(sys.argv[1])
    out = {}

    def state(updates, value):
        return dict(model_state={"w": torch.full((20000,), float(value))}, target_state={},
                    optimizer_state={}, counters={"updates": updates}, config={"n": updates})

    def attempt(what, fn):
        try:
            fn()
            out[what] = "ok"
        except OSError as exc:
            out[what] = errno.errorcode.get(exc.errno, str(exc.errno))

    def look(tag):
        d = ck.checkpoint_dir(run)
        out[tag] = {
            "files": sorted(p.name for p in d.iterdir()),
            "latest": ck.load_checkpoint(d / ck.LATEST)["counters"]["updates"],
            "mark": ck.load_version_mark(run),
            "config": json.loads((run / "config.json").read_text()),
            "describe": ck.describe_latest(run),
            "free_kib": os.statvfs(run).f_bavail * os.statvfs(run).f_frsize // 1024,
        }

    ck.save_run_checkpoint(run, **state(1, 1.0))
    ck.save_json(run / "config.json", {"written": 1})
    out["mark1"] = ck.save_version_mark(run, 10)
    # Room for part of a checkpoint (about 80 KB each), not all of it: the write fails mid-file.
    smallfs.fill(run / "filler", leave_kib=40)
    attempt("partial", lambda: ck.save_run_checkpoint(run, **state(2, 2.0)))
    look("after_partial")
    smallfs.fill(run / "filler")  # now not a byte left
    attempt("full", lambda: ck.save_run_checkpoint(run, **state(3, 3.0)))
    attempt("config", lambda: ck.save_json(run / "config.json", {"written": 3}))
    out["mark2"] = ck.save_version_mark(run, 11)  # no room for a new file: rewritten in place
    look("after_full")
    (run / "filler").unlink()  # room again: the next try works
    attempt("again", lambda: ck.save_run_checkpoint(run, **state(4, 4.0)))
    ck.save_json(run / "config.json", {"written": 4})
    out["mark3"] = ck.save_version_mark(run, 12)
    look("after_room")
    print("RESULT " + json.dumps(out))
    """
)


def test_a_full_disk_keeps_the_last_good_checkpoint_and_the_mark(tmp_path: Path) -> None:
    """On a real full filesystem (a 1 MiB tmpfs of its own): a checkpoint that fails mid-file or at its
    first byte raises ENOSPC and leaves latest.pt, the numbered files and config.json as they were, with no
    temporary file; the version mark is still written (in place); once there is room, saving works."""
    if (why := smallfs.unavailable()) is not None:
        pytest.skip(f"no small real filesystem to fill: {why}")
    run = tmp_path / "run"
    run.mkdir()
    argv = smallfs.command(run, 1024, [sys.executable, "-c", FULL_DISK, str(run)])
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line.removeprefix("RESULT "))
    assert out["partial"] == "ENOSPC" and out["full"] == "ENOSPC" and out["config"] == "ENOSPC"
    for tag in ("after_partial", "after_full"):
        seen = out[tag]
        assert seen["files"] == ["ckpt-1.pt", "latest.pt"], seen  # no temporary file, no ckpt-2/3
        assert seen["latest"] == 1 and seen["config"] == {"written": 1}, seen
        assert "ckpt-1.pt (1 updates" in seen["describe"], seen
    assert out["after_full"]["free_kib"] == 0
    assert out["mark1"] is out["mark2"] is out["mark3"] is True
    assert out["after_full"]["mark"] == 11
    assert out["again"] == "ok"
    room = out["after_room"]
    assert room["files"] == ["ckpt-1.pt", "ckpt-4.pt", "latest.pt"] and room["latest"] == 4
    assert room["mark"] == 12 and room["config"] == {"written": 4}
    assert not (tmp_path / "run" / "filler").exists()  # the tmpfs was that process's own: nothing here
