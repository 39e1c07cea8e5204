"""Accept only newer weights: the one check every weights consumer makes.

:class:`WeightsGate` decides whether a version is newer than the last one applied; the local actor
(:class:`common.acting.VectorActor`) and the inference service (:class:`common.inference.InferenceCore`)
each own one. :class:`WeightsInbox` is the transport-free path from a weights message to such a model:
decode and validate it (a bad one is counted and never reaches the model), ask the gate, apply.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from common import wire

if TYPE_CHECKING:  # torch only for the annotations: importing this module stays torch-free
    import torch

log = logging.getLogger("ncpdoom.weights")


class WeightsGate:
    """Accepts a weights version only if it is newer than the last one accepted (thread-safe).

    ``last`` starts at -1, so the first version (0 or more: the wire refuses negative ones) passes."""

    def __init__(self, last: int = -1) -> None:
        self._last = last
        self._lock = threading.Lock()

    @property
    def last(self) -> int:
        return self._last

    def newer(self, version: int) -> bool:
        """Whether ``version`` would be accepted, without accepting it (to skip work on an old one)."""
        with self._lock:
            return version > self._last

    def accept(self, version: int) -> bool:
        """Accept ``version`` (and remember it) if it is newer than the last; False otherwise."""
        with self._lock:
            if version <= self._last:
                return False
            self._last = version
            return True

    def apply(self, version: int, load: Callable[[], object]) -> bool:
        """If ``version`` is newer, call ``load()`` and then accept it; a ``load`` that raises leaves the
        gate where it was (the next copy of those weights is tried again). False if not newer."""
        if not self.newer(version):
            return False
        load()
        return self.accept(version)


class WeightsTarget(Protocol):
    """What :class:`WeightsInbox` feeds: a model with a gate in front of its ``load_weights``."""

    @property
    def model(self) -> torch.nn.Module: ...

    @property
    def weights_gate(self) -> WeightsGate: ...

    def load_weights(self, state_dict: dict[str, torch.Tensor], version: int) -> bool: ...


class WeightsInbox:
    """Decodes weight messages for one model and applies only versions newer than the last applied."""

    def __init__(
        self, target: WeightsTarget, model_name: str, rejects: wire.RejectCounter, scenario: str = "basic"
    ) -> None:
        from common.models import state_dict_to_numpy

        self.target = target
        self.model_name = model_name
        self.scenario = scenario  # weights trained on another scenario are rejected (counted), never loaded
        self.expected = wire.tensor_spec(state_dict_to_numpy(target.model.state_dict()))
        self.rejects = rejects

    @property
    def gate(self) -> WeightsGate:
        return self.target.weights_gate

    def offer(self, payload: bytes) -> bool:
        """Decode, check and apply one weights message; True if the model now runs it."""
        try:
            msg = wire.decode_weights(
                payload, model_name=self.model_name, scenario=self.scenario, expected=self.expected
            )
        except wire.WireError as exc:
            self.rejects.reject("weights", exc)
            return False
        if not self.gate.newer(msg.version):
            return False  # older than what we run: not worth converting
        from common.models import state_dict_from_numpy

        applied = self.target.load_weights(state_dict_from_numpy(msg.tensors), msg.version)
        if applied:
            log.debug("weights version %d applied", msg.version)
        return applied
