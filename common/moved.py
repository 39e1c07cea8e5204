"""Where names and modules of earlier releases live now.

A name once imported from a package's own ``__init__`` (``from common.wire import encode_experience``)
still resolves, with a :class:`DeprecationWarning` that names its home. A module that is gone fails at
import with one line that names its new home.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from types import ModuleType
from typing import Any

MODULES = {
    "common.files": "common.atomic",
    "common.types": "common.sequences (Sequence, NUM_ACTIONS) and common.learning.replay (Batch)",
    "common.preprocess": "common.env.preprocess",
    "common.keys": "common.wire.keys",
    "common.messages": "common.wire.schema",
    "common.stepwire": "common.wire.codec",
    "common.wire.stepcodec": "common.wire.codec",
    "common.guard": "common.wire.admission",
    "common.bounds": "common.wire.admission",
    "common.limits": "common.wire.limits",
    "common.inbox": "common.wire.inbox",
    "common.models": "common.agent.models",
    "common.ltc": "common.agent.ltc",
    "common.cnn_pair": "common.agent.cnn_pair",
    "common.exploration": "common.agent.exploration",
    "common.acting": "common.agent.acting",
    "common.inference": "common.agent.inference",
    "common.weights_gate": "common.agent.weights_gate",
    "common.evaluation": "common.agent.evaluation",
    "common.explain": "common.agent.explain",
    "common.replay": "common.learning.replay",
    "common.pacing": "common.learning.pacing",
    "common.checkpoint": "common.learning.checkpoint",
    "common.device": "common.learning.device",
    "common.serial": "common.learning.serial",
    "common.learner_core": "common.learning.learner",
    "common.tb": "common.metrics.tensorboard",
    "common.outbox": "services.actor.service",
    "common.steptiming": "services.actor.steptiming",
    "common.benchmarks": "services.bench",
}


def attribute_finder(package: str, table: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` resolving ``table``'s old names (``"name": "module:attribute"``)."""

    def __getattr__(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attribute = table[name].partition(":")
        warnings.warn(f"{package}.{name} is now {module}.{attribute}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), attribute)

    return __getattr__


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Fails the import of a module that is gone with one line that names its new home."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname in MODULES:
            raise ModuleNotFoundError(f"{fullname} is now {MODULES[fullname]}", name=fullname)
        return None


def install() -> None:
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
