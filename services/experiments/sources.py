"""Where evaluated weights come from: a checkpoint file (its own stored config) or the live learner.

A checkpoint holds the full config it was trained with; evaluation rebuilds the model from it, then
applies the command line's ``--set`` overrides (e.g. ``env.noise_sigma``) on top. The live learner is
asked over Zenoh (``common.wire.keys.weights(run)``, the queryable every late-joining actor uses).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import torch

from common.agent.models import RecurrentQNet, model_for, state_dict_from_numpy, state_dict_to_numpy
from common.config import MODEL_NAMES, Config, load_config
from common.learning.checkpoint import CheckpointError, check_fits, check_scenario, load_checkpoint
from common.wire import codec, keys

log = logging.getLogger(__name__)


@dataclass
class LoadedPolicy:
    cfg: Config
    model: RecurrentQNet
    source: str  # the checkpoint path, or zenoh:<endpoint>#<run>@v<version>
    meta: dict[str, Any]  # counters of the checkpoint (updates, env_steps, ...) or the weights version


def config_from_stored(stored: dict[str, Any], overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The stored config (fields this code no longer knows dropped, with a warning), then overrides."""
    flat = []
    for section, values in stored.items():
        known = Config.model_fields.get(section)
        if known is None or not isinstance(values, dict):
            log.warning("stored config: unknown section %r ignored", section)
            continue
        fields = type(getattr(Config(), section)).model_fields
        for name, value in values.items():
            if name not in fields:
                log.warning("stored config: unknown field %s.%s ignored", section, name)
                continue
            flat.append(f"{section}.{name}={json.dumps(value)}")
    return load_config(None, [*flat, *overrides], environ={})


def from_checkpoint(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> LoadedPolicy:
    """Load RUN_DIR/checkpoints/latest.pt (or any checkpoint): model named by its stored config."""
    data = load_checkpoint(path)
    cfg = config_from_stored(data["config"], overrides)
    check_scenario(path, data, cfg.env.scenario, "evaluate")
    model = model_for(cfg)
    check_fits(path, data, model.state_dict(), cfg.to_dict(), "evaluate")  # one line naming both models
    try:
        model.load_state_dict(data["model_state"])
    except RuntimeError as exc:
        detail = str(exc).strip().splitlines()[0][:300]
        raise CheckpointError(f"{path}: weights do not fit model {cfg.model.name!r}: {detail}") from None
    return LoadedPolicy(cfg, model.eval(), str(path), dict(data["counters"]))


def peek_model_name(payload: bytes) -> str:
    """The model a weights message is for, read before the full, validated decode."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        name = obj["model"] if isinstance(obj, dict) else None
    except Exception as exc:
        raise codec.WireError(f"weights: unreadable ({type(exc).__name__}: {exc})") from None
    if name not in MODEL_NAMES:
        raise codec.WireError(f"weights: for unknown model {name!r}")
    return str(name)


def from_live_learner(cfg: Config, timeout_s: float = 10.0) -> LoadedPolicy:
    """Ask the run's learner for its latest weights (the model named in the message, the rest of the
    model config from ``cfg``: pass the run's config.json with ``--config`` if it is not the default)."""
    from services.bus import ask, open_session

    payload = None
    with open_session(cfg.net) as session:
        # ask() waits in Python: a SIGTERM or Ctrl-C ends the wait at once (zenoh's iterator would not)
        for reply in ask(session.get, keys.weights(cfg.net.run), timeout_s):
            if reply.ok is not None:
                payload = reply.ok.payload.to_bytes()
                break
    if payload is None:
        raise codec.WireError(
            f"no learner answered {keys.weights(cfg.net.run)} via {cfg.net.connect} within {timeout_s:g} s"
        )
    name = peek_model_name(payload)
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"name": name})})
    model = model_for(cfg)
    expected = codec.tensor_spec(state_dict_to_numpy(model.state_dict()))
    msg = codec.decode_weights(payload, model_name=name, scenario=cfg.env.scenario, expected=expected)
    model.load_state_dict(state_dict_from_numpy(msg.tensors))
    source = f"zenoh:{','.join(cfg.net.connect)}#{cfg.net.run}@v{msg.version}"
    return LoadedPolicy(cfg, model.eval(), source, {"policy_version": msg.version, "digest": msg.digest})


def untrained(cfg: Config, seed: int = 0) -> LoadedPolicy:
    """A freshly initialised network (a baseline, and what tests use)."""
    torch.manual_seed(seed)
    return LoadedPolicy(cfg, model_for(cfg).eval(), "untrained", {})
