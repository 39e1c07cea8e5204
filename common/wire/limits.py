"""Byte limits of what crosses the network, derived from the configuration.

Three kinds of bound, from the tightest to the widest:

* per message, per kind: the decoders' own ``max_bytes`` (:func:`kind_limits`). A receiving callback
  drops a payload over it before queueing it (common/wire/inbox.py): the decoder would refuse it unread.
* per queue: the bytes a service's inbound queue may hold (:func:`ingest_queue_bytes`,
  :func:`infer_queue_bytes`, ``monitor.inbox_bytes``), sized from the legitimate messages it receives.
* per session: Zenoh's ``transport/link/rx/max_message_size`` (:func:`session_max_message_bytes`), the
  largest message a router reassembles (Zenoh's default is 1 GiB). Every session and the router's
  config (deploy/zenoh.json5) set it to the largest legitimate message of the run with a margin:

  - weights: at most ``codec.MAX_WEIGHTS_BYTES`` (64 MiB; what every weights decoder accepts, far above
    the real models: tests/wire/test_limits.py measures each head at the largest frame size);
  - experience: ``MAX_SEND_SEQUENCES`` (actor.send_sequences' upper bound, 64) sequences at the
    configured ``replay.seq_len`` and ``env.frame_size`` (:func:`experience_bytes`);
  - observations and actions of remote inference (``codec.MAX_STEP_BYTES``, 256 KiB), previews
    (``codec.MAX_PREVIEW_BYTES``, 256 KiB) and JSON messages (``codec.MAX_JSON_BYTES``, 1 MiB);

  times :data:`SESSION_MARGIN`, rounded up to a MiB. With the default configuration that is 80 MiB.

No torch here: the router and the monitor import this.
"""

from __future__ import annotations

import functools
import math

from common.config import ActorConfig, Config
from common.wire import codec

MAX_SEND_SEQUENCES = int(
    next(m.le for m in ActorConfig.model_fields["send_sequences"].metadata if hasattr(m, "le"))
)
SESSION_MARGIN = 1.25
STATE_SIZE_BOUND = 4096  # floats of recurrent state per sequence, above any head of the defaults
MIB = 2**20


def state_size_bound(cfg: Config) -> int:
    """An upper bound of the recurrent state's size (an lstm carries two of ``hidden_size``)."""
    return max(STATE_SIZE_BOUND, 2 * (cfg.model.hidden_size or 0))


def experience_bytes(cfg: Config, sequences: int, state_size: int | None = None) -> int:
    """An upper bound of an experience message of ``sequences`` sequences of this run."""
    state = state_size_bound(cfg) if state_size is None else state_size
    return codec.experience_limit(cfg.replay.seq_len, cfg.env.frame_size, state, sequences)


def kind_limits(cfg: Config, state_size: int | None = None) -> dict[str, int]:
    """kind -> the largest payload its decoder accepts (an ``alive`` token carries none)."""
    state = state_size_bound(cfg) if state_size is None else state_size
    return {
        "experience": codec.experience_limit(cfg.replay.seq_len, cfg.env.frame_size, state),
        "weights": codec.MAX_WEIGHTS_BYTES,
        "obs": codec.MAX_STEP_BYTES,
        "action": codec.MAX_STEP_BYTES,
        "preview": codec.MAX_PREVIEW_BYTES,
        "episode": codec.MAX_JSON_BYTES,
        "stats": codec.MAX_JSON_BYTES,
        "heartbeat": codec.MAX_JSON_BYTES,
        "pace": codec.MAX_JSON_BYTES,
        "summary": codec.MAX_JSON_BYTES,
        "alive": 0,
        "query": 4096,  # the queryables ignore payloads: a legitimate query carries none
    }


def largest_legitimate(cfg: Config) -> dict[str, int]:
    """kind -> the largest message a well-behaved process of this run sends."""
    return {
        "weights": codec.MAX_WEIGHTS_BYTES,
        "experience": experience_bytes(cfg, MAX_SEND_SEQUENCES),
        "obs": codec.MAX_STEP_BYTES,
        "preview": codec.MAX_PREVIEW_BYTES,
        "json": codec.MAX_JSON_BYTES,
    }


def session_max_message_bytes(cfg: Config) -> int:
    """Zenoh's ``transport/link/rx/max_message_size`` for this run (see the module's docstring)."""
    largest = max(largest_legitimate(cfg).values())
    return math.ceil(largest * SESSION_MARGIN / MIB) * MIB


@functools.cache
def default_session_max_message_bytes() -> int:
    """:func:`session_max_message_bytes` of the default configuration."""
    return session_max_message_bytes(Config())


def ingest_queue_bytes(cfg: Config, state_size: int | None = None) -> int:
    """The learner's ingest queue in bytes: ``learn.ingest_queue_bytes``, or by default room for
    ``learn.ingest_queue`` messages of ``actor.send_sequences`` sequences and for two of the largest
    message the learner accepts."""
    if cfg.learn.ingest_queue_bytes is not None:
        return cfg.learn.ingest_queue_bytes
    typical = experience_bytes(cfg, cfg.actor.send_sequences, state_size)
    return max(cfg.learn.ingest_queue * typical, 2 * kind_limits(cfg, state_size)["experience"])


def obs_bytes(cfg: Config) -> int:
    """An upper bound of one legitimate observation message (a frame and a few scalars)."""
    return cfg.env.frame_size**2 + 1024


def infer_queue_bytes(cfg: Config) -> int:
    """The inference service's queue in bytes: ``infer.queue_bytes``, or by default ``infer.queue``
    observations of this run's frame size, and at least 16 at the decoder's limit."""
    if cfg.infer.queue_bytes is not None:
        return cfg.infer.queue_bytes
    return max(cfg.infer.queue * obs_bytes(cfg), 16 * codec.MAX_STEP_BYTES)


def main(argv: list[str] | None = None) -> int:
    """``python -m common.wire.limits [--config FILE] [--set SECTION.FIELD=VALUE ...]``: the run's limits."""
    import argparse
    import json

    from common.config import load_config

    parser = argparse.ArgumentParser(prog="python -m common.wire.limits", description=main.__doc__)
    parser.add_argument("--config", default=None, help="a TOML config file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.overrides, environ={})
    out = {
        "session_max_message_bytes": session_max_message_bytes(cfg),
        "largest_legitimate": largest_legitimate(cfg),
        "kind_limits": kind_limits(cfg),
        "learner_ingest_queue_bytes": ingest_queue_bytes(cfg),
        "infer_queue_bytes": infer_queue_bytes(cfg),
        "monitor_inbox_bytes": cfg.monitor.inbox_bytes,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
