"""Accept only weights a learner can have published: the one check every weights consumer makes.

:class:`WeightsGate` follows one learner *epoch* (a random id each learner start draws,
:func:`new_epoch`, carried by every weights message) and, within it, only versions that move forward.
Weights of another epoch are adopted at once: a restarted learner is followed with its first message,
whatever its versions. Within the followed epoch a version further ahead of the last one applied than
any learner can publish in the time since (``max_jump`` plus ``max_rate`` per second) is refused as
forged, so one digest-valid message with a far-future version cannot make every later real version look
old. And should a version within that bound never be continued, :data:`RESUME_AFTER` rising versions
below it in a row (a learner's stream going on under it) are followed again: a one-off forgery costs
an actor at most that many publishes. An old copy arriving late (a slow query reply) is a single
message, never such a run. What no gate can stop is a sender who keeps forging: that needs the
router's access rules (``--secure``), under which only the learner may publish weights.

The local actor (:class:`common.agent.acting.VectorActor`) and the inference service
(:class:`common.agent.inference.InferenceCore`) each own a gate. :class:`WeightsInbox` is the transport-free
path from a weights message to such a model: decode and validate it (a bad one is counted and never
reaches the model), ask the gate (a version refused as too far ahead is counted too), apply.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, Protocol

from common.wire import admission, codec

if TYPE_CHECKING:  # torch only for the annotations: importing this module stays torch-free
    import torch

    from common.config import ActorConfig

log = logging.getLogger("ncpdoom.weights")

RESUME_AFTER = 3  # rising versions in a row below the one followed, in its epoch, that are followed again
MAX_RATE = 1000.0  # versions a second no learner publishes faster than (each is a full state dict)
MAX_JUMP = 1000  # versions ahead of the last one applied that are taken however little time has passed


def new_epoch() -> str:
    """A fresh learner epoch: 128 random bits in hex (:data:`common.wire.codec.EPOCH_RE`)."""
    return secrets.token_hex(16)


def _clock() -> float:
    """Seconds that go on while the machine sleeps (a suspended actor must not refuse what the learner
    published meanwhile as too far ahead): CLOCK_BOOTTIME where there is one."""
    boottime = getattr(time, "CLOCK_BOOTTIME", None)
    return time.clock_gettime(boottime) if boottime is not None else time.monotonic()


class Verdict(NamedTuple):
    take: bool
    reason: str  # "new epoch", "newer", "resumed"; or "repeat", "old", "too far"


class WeightsGate:
    """Which ``(epoch, version)`` to apply (thread-safe). ``last`` starts at -1 with no epoch, so the
    first weights pass whatever their version."""

    def __init__(
        self,
        *,
        max_rate: float = MAX_RATE,
        max_jump: int = MAX_JUMP,
        clock: Callable[[], float] = _clock,
    ) -> None:
        self._epoch: str | None = None
        self._last = -1
        self._since = clock()  # when the last version was applied
        self._below: list[int] = []  # rising versions refused in a row as older than the last, this epoch
        self.max_rate, self.max_jump = max_rate, max_jump
        self._clock = clock
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, actor: ActorConfig) -> WeightsGate:
        return cls(max_rate=actor.weights_max_rate, max_jump=actor.weights_max_jump)

    @property
    def last(self) -> int:
        return self._last

    @property
    def epoch(self) -> str | None:
        """The learner epoch followed (None before any weights)."""
        return self._epoch

    def allowance(self) -> int:
        """How far ahead of the last version applied the next may be, now."""
        return self.max_jump + int(self.max_rate * max(0.0, self._clock() - self._since))

    def _judge(self, version: int, epoch: str) -> Verdict:
        if epoch != self._epoch:
            return Verdict(True, "new epoch")
        if version == self._last:
            return Verdict(False, "repeat")
        if version < self._last:
            resumed = len(self._below) >= RESUME_AFTER and self._below[-1] == version
            return Verdict(True, "resumed") if resumed else Verdict(False, "old")
        if version - self._last > self.allowance():
            return Verdict(False, "too far")
        return Verdict(True, "newer")

    def offer(self, version: int, epoch: str = "") -> Verdict:
        """Judge a version that arrived, remembering an old one (a run of them below the followed
        version is followed again); nothing is applied."""
        with self._lock:
            verdict = self._judge(version, epoch)
            if verdict.reason == "old":
                if not self._below or version <= self._below[-1]:
                    self._below = []
                self._below = [*self._below[1 - RESUME_AFTER :], version]  # the last few are enough
                verdict = self._judge(version, epoch)
            return verdict

    def newer(self, version: int, epoch: str = "") -> bool:
        """Whether ``version`` would be accepted, without accepting it (to skip work on an old one)."""
        with self._lock:
            return self._judge(version, epoch).take

    def accept(self, version: int, epoch: str = "") -> bool:
        """Accept ``version`` of ``epoch`` (and remember both) if the gate takes it; False otherwise."""
        with self._lock:
            verdict = self._judge(version, epoch)
            if not verdict.take:
                return False
            if self._epoch is None:
                log.info("following weights version %d of learner epoch %s", version, epoch or "(none)")
            elif verdict.reason != "newer":
                why = (
                    "a new learner"
                    if verdict.reason == "new epoch"
                    else "the learner's versions went on below"
                )
                log.info(
                    "following weights version %d of learner epoch %s (%s; was version %d of %s)",
                    version,
                    epoch or "(none)",
                    why,
                    self._last,
                    self._epoch or "(none)",
                )
            self._epoch, self._last, self._since, self._below = epoch, version, self._clock(), []
            return True

    def apply(self, version: int, load: Callable[[], object], epoch: str = "") -> bool:
        """If the gate takes ``version``, call ``load()`` and then accept it; a ``load`` that raises leaves
        the gate where it was (the next copy of those weights is tried again). False if not taken."""
        if not self.newer(version, epoch):
            return False
        load()
        return self.accept(version, epoch)


class GatedModel:
    """A model that follows the learner's weights through a :class:`WeightsGate` (the acting core and
    the inference core): ``policy_version`` is the version of the weights it acts with."""

    model: torch.nn.Module
    weights_gate: WeightsGate
    policy_version: int

    def load_weights(self, state_dict: dict[str, torch.Tensor], version: int, epoch: str = "") -> bool:
        """Swap in the weights if the gate takes them: a new learner epoch, or a newer version of the one
        followed; else they are ignored."""
        if not self.weights_gate.apply(version, lambda: self.model.load_state_dict(state_dict), epoch):
            return False
        self.policy_version = int(version)
        return True


class WeightsTarget(Protocol):
    """What :class:`WeightsInbox` feeds: a model with a gate in front of its ``load_weights``."""

    @property
    def model(self) -> torch.nn.Module: ...

    @property
    def weights_gate(self) -> WeightsGate: ...

    def load_weights(self, state_dict: dict[str, torch.Tensor], version: int, epoch: str = "") -> bool: ...


class WeightsInbox:
    """Decodes weight messages for one model and applies only what its gate takes."""

    def __init__(
        self,
        target: WeightsTarget,
        model_name: str,
        rejects: admission.RejectCounter,
        scenario: str = "basic",
    ) -> None:
        from common.agent.models import state_dict_to_numpy

        self.target = target
        self.model_name = model_name
        self.scenario = scenario  # weights trained on another scenario are rejected (counted), never loaded
        self.expected = codec.tensor_spec(state_dict_to_numpy(target.model.state_dict()))
        self.rejects = rejects

    @property
    def gate(self) -> WeightsGate:
        return self.target.weights_gate

    def offer(self, payload: bytes) -> bool:
        """Decode, check and apply one weights message; True if the model now runs it."""
        try:
            msg = codec.decode_weights(
                payload, model_name=self.model_name, scenario=self.scenario, expected=self.expected
            )
        except codec.WireError as exc:
            self.rejects.reject("weights", exc)
            return False
        verdict = self.gate.offer(msg.version, msg.epoch)
        if verdict.reason == "too far":  # no learner publishes that fast: a forgery, counted
            self.rejects.reject(
                "weights version",
                f"v{msg.version} of epoch {msg.epoch or '(none)'} is more than {self.gate.allowance()} "
                f"versions ahead of v{self.gate.last}",
            )
            return False
        if not verdict.take:
            return False  # older than what we run: not worth converting
        from common.agent.models import state_dict_from_numpy

        applied = self.target.load_weights(state_dict_from_numpy(msg.tensors), msg.version, msg.epoch)
        if applied:
            log.debug("weights version %d of epoch %s applied", msg.version, msg.epoch)
        return applied
