"""R2D2-style sequence replay: preallocated circular numpy storage, uniform or prioritised sampling.

Priorities follow Schaul et al. (2016) as used by R2D2: a sequence is drawn with probability
``p_i^alpha / sum_j p_j^alpha``, where ``p_i`` is :func:`seq_priority` of its last TD errors (new
sequences get the largest priority seen so far); importance weights ``(N * P(i))^-beta`` are
divided by the batch's largest weight so they only ever scale the loss down.

:meth:`SequenceReplay.save` writes the filled slots to one file (a JSON header, the raw arrays, a sha256
of both; atomically, through :func:`common.atomic.atomic_write`) and :meth:`SequenceReplay.load` reads
them back straight into the preallocated arrays (no second copy in memory, no pickle): the learner keeps
its replay over a graceful restart (services/learner/service.py).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike

from common import atomic
from common.config import ReplayConfig
from common.sequences import NUM_ACTIONS, Sequence

PRIORITY_FLOOR = 1e-6  # keeps every stored sequence drawable, even with a zero TD error
REPLAY_MAGIC = b"ncpdoom-replay\n"
REPLAY_FORMAT = 1
_HEADER_MAX = 1 << 20
_DIGEST_BYTES = 32  # sha256
# the arrays a replay file holds, in file order (their filled slots [:size])
STORED = (
    "obs",
    "actions",
    "rewards",
    "terminated",
    "truncated",
    "mask",
    "state",
    "first",
    "policy_version",
    "priority",
    "dropped",
)


class ReplayFileError(ValueError):
    """A replay file that cannot be restored: damaged, of another shape, or tied to another checkpoint."""


class SumTree:
    """A binary sum tree over ``capacity`` non-negative leaves, vectorised with numpy.

    Leaf ``i`` lives at ``tree[size + i]`` (``size`` is the next power of two); node ``k`` holds
    ``tree[2k] + tree[2k + 1]``; the root is ``tree[1]``.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.size = 1 << max(0, (capacity - 1).bit_length())
        self.depth = self.size.bit_length() - 1
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        return self.tree[self.size + np.asarray(indices, dtype=np.int64)]

    def set(self, indices: np.ndarray, values: np.ndarray) -> None:
        """Set leaves (the last write wins for a repeated index) and repair their ancestors."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        vals = np.broadcast_to(np.asarray(values, dtype=np.float64), idx.shape)
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.capacity:
            raise IndexError(f"sum-tree index out of range [0, {self.capacity}): {idx.min()}..{idx.max()}")
        if not np.isfinite(vals).all() or (vals < 0).any():
            raise ValueError("sum-tree values must be finite and >= 0")
        nodes = self.size + idx
        self.tree[nodes] = vals
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes // 2)

    def find(self, values: np.ndarray) -> np.ndarray:
        """For each ``v`` in ``[0, total)``, the leaf whose cumulative range holds it.

        A subtree whose sum is zero is never entered, so rounding can never select an empty leaf.
        """
        v = np.array(values, dtype=np.float64)
        node = np.ones(v.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * node
            left_sum = self.tree[left]
            right = (v >= left_sum) & (self.tree[left + 1] > 0)
            v = np.where(right, v - left_sum, v)
            node = np.where(right, left + 1, left)
        return node - self.size


class SequenceReplay:
    """A bounded store of :class:`Sequence` s with circular overwrite (oldest first).

    A new sequence gets the largest priority now stored, so it is likely drawn soon after it arrives.

    All arrays are allocated in the constructor, so :attr:`nbytes` is the whole footprint and a run
    that does not fit fails at start, not hours in. Thread-safe: the learner may add from a receiving
    thread while it samples in another.

    Priority updates address slots: if a slot was overwritten between ``sample`` and
    ``update_priorities`` the new occupant gets the stale priority (as in R2D2; harmless, rare).
    """

    def __init__(
        self,
        capacity: int,
        seq_len: int,
        frame_size: int,
        state_size: int,
        prioritized: bool = True,
        priority_exponent: float = 0.6,
        importance_exponent: float = 0.4,
        seed: int | None = 0,
        max_bytes: int | None = None,
        num_actions: int = NUM_ACTIONS,
    ) -> None:
        if capacity < 1 or seq_len < 1 or frame_size < 1 or state_size < 0:
            raise ValueError(
                f"bad replay shape: capacity={capacity}, seq_len={seq_len}, frame_size={frame_size}, "
                f"state_size={state_size}"
            )
        need = self.memory_bytes(capacity, seq_len, frame_size, state_size)
        if max_bytes is not None and need > max_bytes:
            raise MemoryError(
                f"replay needs {need / 2**30:.2f} GiB for capacity={capacity}, seq_len={seq_len}, "
                f"frame_size={frame_size}, over the limit of {max_bytes / 2**30:.2f} GiB: "
                "lower replay.capacity"
            )
        self.capacity = capacity
        self.seq_len = seq_len
        self.frame_size = frame_size
        self.state_size = state_size
        self.num_actions = num_actions
        self.prioritized = prioritized
        self.priority_exponent = priority_exponent
        self.importance_exponent = importance_exponent
        self.rng = np.random.default_rng(seed)
        t, f = seq_len, frame_size
        self.obs = np.zeros((capacity, t + 1, f, f), dtype=np.uint8)
        self.actions = np.zeros((capacity, t), dtype=np.uint8)
        self.rewards = np.zeros((capacity, t), dtype=np.float32)
        self.terminated = np.zeros((capacity, t), dtype=bool)
        self.truncated = np.zeros((capacity, t), dtype=bool)
        self.mask = np.zeros((capacity, t), dtype=bool)
        self.state = np.zeros((capacity, state_size), dtype=np.float32)
        self.first = np.zeros(capacity, dtype=bool)
        self.policy_version = np.zeros(capacity, dtype=np.int64)
        self.priority = np.ones(capacity, dtype=np.float64)  # p_i, before the exponent
        self.dropped = np.zeros(capacity, dtype=bool)  # slots emptied by drop(), until the next add
        self._dropped_count = 0
        self.tree = SumTree(capacity) if prioritized else None
        self.pos = 0  # the slot the next add writes
        self.size = 0
        self.added = 0  # sequences added since construction
        self._lock = threading.Lock()

    @classmethod
    def from_config(
        cls,
        cfg: ReplayConfig,
        frame_size: int,
        state_size: int,
        seed: int | None = 0,
        max_bytes: int | None = None,
        num_actions: int = NUM_ACTIONS,
    ) -> SequenceReplay:
        return cls(
            capacity=cfg.capacity,
            seq_len=cfg.seq_len,
            frame_size=frame_size,
            state_size=state_size,
            prioritized=cfg.prioritized,
            priority_exponent=cfg.priority_exponent,
            importance_exponent=cfg.importance_exponent,
            seed=seed,
            max_bytes=max_bytes,
            num_actions=num_actions,
        )

    @staticmethod
    def memory_bytes(capacity: int, seq_len: int, frame_size: int, state_size: int) -> int:
        """Bytes of the arrays a replay of this shape allocates (the sum tree included)."""
        t = seq_len
        per_seq = (t + 1) * frame_size * frame_size + t * (1 + 4 + 1 + 1 + 1) + 4 * state_size + 1 + 8 + 8 + 1
        tree = 2 * (1 << max(0, (capacity - 1).bit_length())) * 8
        return capacity * per_seq + tree

    @property
    def nbytes(self) -> int:
        arrays = (
            self.obs,
            self.actions,
            self.rewards,
            self.terminated,
            self.truncated,
            self.mask,
            self.state,
            self.first,
            self.policy_version,
            self.priority,
            self.dropped,
        )
        return sum(a.nbytes for a in arrays) + (self.tree.tree.nbytes if self.tree is not None else 0)

    def __len__(self) -> int:
        """The sequences that can be drawn: those stored, less those dropped."""
        return self.size - self._dropped_count

    def add(self, seq: Sequence, priority: float | None = None) -> int:
        """Store a sequence (validated) over the oldest one when full; return its slot."""
        seq.validate(self.seq_len, self.frame_size, self.state_size, self.num_actions)
        with self._lock:
            i = self.pos
            self.obs[i] = seq.obs
            self.actions[i] = seq.actions
            self.rewards[i] = seq.rewards
            self.terminated[i] = seq.terminated
            self.truncated[i] = seq.truncated
            self.mask[i] = seq.mask
            self.state[i] = seq.state
            self.first[i] = seq.first
            self.policy_version[i] = seq.policy_version
            if self.dropped[i]:
                self.dropped[i] = False
                self._dropped_count -= 1
            if self.tree is not None:
                p = self._max_priority() if priority is None else self._check_priorities(priority)[0]
                self.priority[i] = p
                self.tree.set(np.array([i]), self._scaled(p))
            self.pos = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
            self.added += 1
            return i

    def sample(self, batch_size: int, importance_exponent: float | None = None) -> Batch:
        """Draw ``batch_size`` sequences (with replacement) as a Batch of CPU tensors.

        Prioritised draws are stratified: one uniform draw in each of ``batch_size`` equal slices of
        the total priority mass, which lowers the variance of the batch composition.
        """
        if batch_size < 1:
            raise ValueError(f"sample: batch_size must be >= 1, got {batch_size}")
        beta = self.importance_exponent if importance_exponent is None else importance_exponent
        with self._lock:
            if self.size == self._dropped_count:
                raise ValueError("sample: the replay is empty")
            if self.tree is None:
                if self._dropped_count:  # rare: only after drop(); draw among the slots left
                    idx = self.rng.choice(np.flatnonzero(~self.dropped[: self.size]), size=batch_size)
                else:
                    idx = self.rng.integers(0, self.size, size=batch_size)
                weights = np.ones(batch_size, dtype=np.float32)
            else:
                total = self.tree.total
                u = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
                idx = np.minimum(self.tree.find(np.minimum(u, np.nextafter(total, 0))), self.size - 1)
                probs = self.tree.get(idx) / total
                w = (self.size * probs) ** (-beta)
                weights = (w / w.max()).astype(np.float32)
            return Batch(
                obs=torch.from_numpy(self.obs[idx]),
                actions=torch.from_numpy(self.actions[idx].astype(np.int64)),
                rewards=torch.from_numpy(self.rewards[idx]),
                terminated=torch.from_numpy(self.terminated[idx]),
                truncated=torch.from_numpy(self.truncated[idx]),
                mask=torch.from_numpy(self.mask[idx]),
                state=torch.from_numpy(self.state[idx]),
                first=torch.from_numpy(self.first[idx]),
                weights=torch.from_numpy(weights),
                indices=torch.from_numpy(idx.astype(np.int64)),
            )

    def update_priorities(
        self, indices: ArrayLike | torch.Tensor, priorities: ArrayLike | torch.Tensor
    ) -> None:
        """Set the priorities (e.g. :func:`seq_priority` of the last TD errors) of sampled slots.

        A no-op for a uniform replay, so the learner can call it unconditionally.
        """
        if self.tree is None:
            return
        idx = _to_numpy(indices).astype(np.int64).reshape(-1)
        p = self._check_priorities(priorities)
        if p.shape != idx.shape:
            raise ValueError(f"update_priorities: {idx.size} indices but {p.size} priorities")
        if idx.size and (idx.min() < 0 or idx.max() >= self.size):
            raise IndexError(
                f"update_priorities: slot out of range [0, {self.size}): {idx.min()}..{idx.max()}"
            )
        with self._lock:
            self.priority[idx] = p
            self.tree.set(idx, self._scaled(p))

    def drop(self, indices: ArrayLike | torch.Tensor) -> int:
        """Empty these slots (sequences that made the learning step non-finite): never drawn again, until
        an add overwrites them; returns how many were newly dropped."""
        idx = np.unique(_to_numpy(indices).astype(np.int64).reshape(-1))
        if idx.size and (idx.min() < 0 or idx.max() >= self.size):
            raise IndexError(f"drop: slot out of range [0, {self.size}): {idx.min()}..{idx.max()}")
        with self._lock:
            new = idx[~self.dropped[idx]]
            self.dropped[new] = True
            self._dropped_count += int(new.size)
            self.priority[new] = 0.0
            if self.tree is not None:
                self.tree.set(new, np.zeros(new.size))  # a zero leaf is never drawn (SumTree.find)
            return int(new.size)

    # -- a file of the replay -----------------------------------------------------------------

    def _header(self) -> dict[str, Any]:
        return {
            "format": REPLAY_FORMAT,
            "capacity": self.capacity,
            "seq_len": self.seq_len,
            "frame_size": self.frame_size,
            "state_size": self.state_size,
            "num_actions": self.num_actions,
            "arrays": [
                [name, getattr(self, name).dtype.str, list(getattr(self, name).shape[1:])] for name in STORED
            ],
        }

    def file_bytes(self, size: int | None = None) -> int:
        """Bytes of the arrays :meth:`save` writes for ``size`` filled slots (now: ``len(self)``); the
        file adds a header of a few hundred bytes and a 32-byte digest."""
        n = self.size if size is None else size
        return sum(n * (getattr(self, name).nbytes // self.capacity) for name in STORED)

    def save(self, path: str | Path, tag: str = "") -> int:
        """Write the filled slots to ``path`` atomically (temporary file, fsync, rename); ``tag`` ties the
        file to something (the learner: the id of the checkpoint written at the same stop). Returns the
        bytes written; raises ``OSError`` for the disk (nothing half-written is left)."""
        with self._lock:
            n = self.size
            header = {**self._header(), "tag": tag, "size": n, "pos": self.pos, "added": self.added}
            head = json.dumps(header).encode()
            written = 0

            def write(f: BinaryIO) -> None:
                nonlocal written
                h = hashlib.sha256()
                for chunk in (REPLAY_MAGIC, struct.pack("<Q", len(head)), head):
                    f.write(chunk)
                    h.update(chunk)
                for name in STORED:
                    buf = _bytes_of(getattr(self, name)[:n])
                    f.write(buf)
                    h.update(buf)
                f.write(h.digest())
                written = f.tell()

            atomic.atomic_write(Path(path), write)
        return written

    def load(self, path: str | Path, tag: str | None = None) -> int:
        """Replace the content with what :meth:`save` wrote to ``path`` (with ``tag``, unless None);
        return the sequences restored. :class:`ReplayFileError` when the file is damaged (its digest),
        of another shape or dtype, or of another tag, and ``OSError`` when it cannot be read: the replay
        is then left empty (or as it was, if the file cannot be opened)."""
        p = Path(path)
        with open(p, "rb") as f, self._lock:
            try:
                n, pos, added = self._read(p, f, tag)
            except BaseException:
                self._clear()
                raise
            self.size, self.pos, self.added = n, pos, added
            self._dropped_count = int(self.dropped[:n].sum())
            if self.tree is not None:
                self.tree.tree[:] = 0.0
                self.tree.set(np.arange(n), self._scaled(self.priority[:n]))
        return n

    def _read(self, p: Path, f: io.BufferedReader, tag: str | None) -> tuple[int, int, int]:
        """Read a replay file into the arrays (under the lock); its (size, pos, added)."""
        h = hashlib.sha256()
        magic = f.read(len(REPLAY_MAGIC))
        if magic != REPLAY_MAGIC:
            raise ReplayFileError(f"{p}: not a replay file")
        raw_len = f.read(8)
        (head_len,) = struct.unpack("<Q", raw_len) if len(raw_len) == 8 else (-1,)
        if not 0 < head_len <= _HEADER_MAX:
            raise ReplayFileError(f"{p}: bad header length {head_len}")
        head = f.read(head_len)
        try:
            header = json.loads(head)
        except ValueError as exc:
            raise ReplayFileError(f"{p}: unreadable header ({exc})") from None
        if not isinstance(header, dict):
            raise ReplayFileError(f"{p}: unreadable header")
        n, pos, added = self._check_header(p, header, tag)
        expected = len(magic) + 8 + head_len + self.file_bytes(n) + _DIGEST_BYTES
        if (actual := os.fstat(f.fileno()).st_size) != expected:
            raise ReplayFileError(f"{p}: {actual} bytes, its header says {expected}: truncated or damaged")
        for chunk in (magic, raw_len, head):
            h.update(chunk)
        for name in STORED:
            buf = _bytes_of(getattr(self, name)[:n])
            _read_into(f, buf)
            h.update(buf)
        if f.read(_DIGEST_BYTES) != h.digest():
            raise ReplayFileError(f"{p}: digest mismatch: the file was modified or damaged after writing")
        self._check_values(p, n)
        return n, pos, added

    def _check_header(self, p: Path, header: dict[str, Any], tag: str | None) -> tuple[int, int, int]:
        """(size, pos, added) of a header that fits this replay, else :class:`ReplayFileError`."""
        if header.get("format") != REPLAY_FORMAT:
            raise ReplayFileError(f"{p}: format {header.get('format')!r}, this code reads {REPLAY_FORMAT}")
        if tag is not None and header.get("tag") != tag:
            raise ReplayFileError(f"{p}: saved with the checkpoint {header.get('tag')!r}, not {tag!r}")
        ours = self._header()
        for key in ("capacity", "seq_len", "frame_size", "state_size", "num_actions", "arrays"):
            if header.get(key) != ours[key]:
                raise ReplayFileError(f"{p}: {key} {header.get(key)!r}, this replay's is {ours[key]!r}")
        n, pos, added = header.get("size"), header.get("pos"), header.get("added")
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in (n, pos, added)):
            raise ReplayFileError(f"{p}: bad counters size={n!r}, pos={pos!r}, added={added!r}")
        assert isinstance(n, int) and isinstance(pos, int) and isinstance(added, int)
        full = n == self.capacity
        if not (0 <= n <= self.capacity and 0 <= pos < self.capacity and added >= n and (full or pos == n)):
            raise ReplayFileError(f"{p}: inconsistent counters size={n}, pos={pos}, added={added}")
        return n, pos, added

    def _check_values(self, p: Path, n: int) -> None:
        """The restored slots hold what :meth:`add` and the priority updates could have stored."""
        problems = []
        if n and int(self.actions[:n].max()) >= self.num_actions:
            problems.append("an action out of range")
        for name in ("terminated", "truncated", "mask", "first", "dropped"):
            if n and int(getattr(self, name)[:n].view(np.uint8).max()) > 1:
                problems.append(f"{name} not boolean")
        if not (np.isfinite(self.rewards[:n]).all() and np.isfinite(self.state[:n]).all()):
            problems.append("a reward or state not finite")
        if not np.isfinite(self.priority[:n]).all() or (self.priority[:n] < 0).any():
            problems.append("a priority not finite and >= 0")
        if (self.policy_version[:n] < 0).any():
            problems.append("a negative policy version")
        if problems:
            raise ReplayFileError(f"{p}: {', '.join(problems)}")

    def _clear(self) -> None:
        self.size = self.pos = self.added = self._dropped_count = 0
        self.dropped[:] = False
        if self.tree is not None:
            self.tree.tree[:] = 0.0

    def priorities(self) -> np.ndarray:
        """The stored priorities ``p_i`` (before the exponent) of the filled slots (ones if uniform)."""
        return self.priority[: self.size].copy()

    def _max_priority(self) -> float:
        """The largest priority now stored (1 while empty): new sequences are drawn soon, and this
        falls back to the TD scale once the early unsampled ones are gone (unlike a running max)."""
        return float(self.priority[: self.size].max()) if self.size else 1.0

    def _scaled(self, p: np.ndarray | float) -> np.ndarray:
        return np.maximum(np.asarray(p, dtype=np.float64), PRIORITY_FLOOR) ** self.priority_exponent

    @staticmethod
    def _check_priorities(priorities: object) -> np.ndarray:
        p = _to_numpy(priorities).astype(np.float64).reshape(-1)
        if not np.isfinite(p).all() or (p < 0).any():
            raise ValueError("priorities must be finite and >= 0")
        return p


def _bytes_of(a: np.ndarray) -> memoryview:
    """The bytes of a C-contiguous array (a slice of the first axis of one is), without a copy."""
    if not a.flags.c_contiguous:
        raise ValueError("replay arrays are C-contiguous")
    return memoryview(a.reshape(-1).view(np.uint8).data)


def _read_into(f: io.BufferedReader, buf: memoryview) -> None:
    got = 0
    while got < len(buf):
        n = f.readinto(buf[got:])
        if not n:
            raise ReplayFileError(f"{getattr(f, 'name', 'replay file')}: ends early")
        got += n


def _to_numpy(x: object) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def seq_priority(
    td_abs: np.ndarray | torch.Tensor, mask: np.ndarray | torch.Tensor, eta: float = 0.9
) -> np.ndarray:
    """R2D2's sequence priority ``eta * max_t |td| + (1 - eta) * mean_t |td|`` over the valid steps.

    ``td_abs`` [B, T] absolute TD errors, ``mask`` [B, T] the steps that were trained. A row with no
    valid step gets priority 0 (replay floors it so it stays drawable).
    """
    td = np.abs(_to_numpy(td_abs).astype(np.float64))
    m = _to_numpy(mask).astype(bool)
    if td.shape != m.shape or td.ndim != 2:
        raise ValueError(f"seq_priority: td_abs {td.shape} and mask {m.shape} must both be [B, T]")
    count = m.sum(axis=1)
    masked = np.where(m, td, 0.0)
    mean = masked.sum(axis=1) / np.maximum(count, 1)
    priority: np.ndarray = (eta * masked.max(axis=1, initial=0.0) + (1.0 - eta) * mean).astype(np.float32)
    return priority


class Batch(NamedTuple):
    """B sequences as torch tensors, as sampled from replay."""

    obs: torch.Tensor  # uint8 [B, T+1, H, W]
    actions: torch.Tensor  # int64 [B, T]
    rewards: torch.Tensor  # float32 [B, T]
    terminated: torch.Tensor  # bool [B, T]
    truncated: torch.Tensor  # bool [B, T]
    mask: torch.Tensor  # bool [B, T]
    state: torch.Tensor  # float32 [B, S]
    first: torch.Tensor  # bool [B]
    weights: torch.Tensor  # float32 [B], importance weights (ones when sampling is uniform)
    indices: torch.Tensor  # int64 [B], replay slots (for priority updates)

    @property
    def batch_size(self) -> int:
        return int(self.actions.shape[0])

    @property
    def seq_len(self) -> int:
        return int(self.actions.shape[1])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return Batch(*(x.to(device, non_blocking=non_blocking) for x in self))

    def on(self, device: torch.device) -> Batch:
        """The batch on the training device: pinned and copied without blocking on CUDA (the copy overlaps
        the previous update), itself on the CPU."""
        if device.type != "cuda":
            return self
        return Batch(*(x.pin_memory() for x in self)).to(device, non_blocking=True)


def stack_sequences(
    seqs: Iterable[Sequence], weights: np.ndarray | None = None, indices: np.ndarray | None = None
) -> Batch:
    """Collate sequences into a Batch without replay (tests, the serial mode's warm start)."""
    seqs = list(seqs)
    if not seqs:
        raise ValueError("stack_sequences: no sequences")
    b = len(seqs)
    w = np.ones(b, np.float32) if weights is None else np.asarray(weights, np.float32)
    idx = np.arange(b, dtype=np.int64) if indices is None else np.asarray(indices, np.int64)

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(s, name) for s in seqs])

    return Batch(
        obs=torch.from_numpy(stack("obs")),
        actions=torch.from_numpy(stack("actions").astype(np.int64)),
        rewards=torch.from_numpy(stack("rewards")),
        terminated=torch.from_numpy(stack("terminated")),
        truncated=torch.from_numpy(stack("truncated")),
        mask=torch.from_numpy(stack("mask")),
        state=torch.from_numpy(stack("state")),
        first=torch.from_numpy(np.array([bool(s.first) for s in seqs])),
        weights=torch.from_numpy(w),
        indices=torch.from_numpy(idx),
    )
