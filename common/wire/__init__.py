"""What crosses the network: the key space (:mod:`~common.wire.keys`), every message's declaration
(:mod:`~common.wire.schema`, rendered into docs/keys.md by :mod:`~common.wire.docs`), the codec
(:mod:`~common.wire.codec`) and what is let in (:mod:`~common.wire.admission`,
:mod:`~common.wire.limits`, :mod:`~common.wire.inbox`). Torch-free: the router, the monitor and a thin
actor import it.

Names once imported from ``common.wire`` itself still resolve, with a warning that names their home.
"""

from common import moved

MOVED = {
    "DTYPES": "common.wire.codec:DTYPES",
    "EPOCH_RE": "common.wire.codec:EPOCH_RE",
    "EXPERIENCE_ADDED": "common.wire.codec:EXPERIENCE_ADDED",
    "EpisodeRecord": "common.wire.schema:EpisodeRecord",
    "ExperienceMsg": "common.wire.codec:ExperienceMsg",
    "Heartbeat": "common.wire.schema:Heartbeat",
    "LearnerStats": "common.wire.schema:LearnerStats",
    "MAX_JSON_BYTES": "common.wire.codec:MAX_JSON_BYTES",
    "MAX_NDIM": "common.wire.codec:MAX_NDIM",
    "MAX_PREVIEW_ACTIONS": "common.wire.schema:MAX_PREVIEW_ACTIONS",
    "MAX_PREVIEW_BYTES": "common.wire.codec:MAX_PREVIEW_BYTES",
    "MAX_PREVIEW_SIDE": "common.wire.codec:MAX_PREVIEW_SIDE",
    "MAX_SEQUENCES_PER_MESSAGE": "common.wire.schema:MAX_SEQUENCES_PER_MESSAGE",
    "MAX_TENSORS": "common.wire.codec:MAX_TENSORS",
    "MAX_WEIGHTS_BYTES": "common.wire.codec:MAX_WEIGHTS_BYTES",
    "Message": "common.wire.schema:Message",
    "Mode": "common.wire.schema:Mode",
    "Pace": "common.wire.schema:Pace",
    "Preview": "common.wire.codec:Preview",
    "RejectCounter": "common.wire.admission:RejectCounter",
    "ReplayFilter": "common.wire.admission:ReplayFilter",
    "SCHEMA_VERSION": "common.wire.schema:SCHEMA_VERSION",
    "Summary": "common.wire.schema:Summary",
    "TensorSpec": "common.wire.codec:TensorSpec",
    "WEIGHTS_ADDED": "common.wire.codec:WEIGHTS_ADDED",
    "WeightsMsg": "common.wire.codec:WeightsMsg",
    "WireError": "common.wire.codec:WireError",
    "check_name": "common.wire.keys:check_name",
    "decode_episode": "common.wire.codec:decode_episode",
    "decode_experience": "common.wire.codec:decode_experience",
    "decode_heartbeat": "common.wire.codec:decode_heartbeat",
    "decode_pace": "common.wire.codec:decode_pace",
    "decode_preview": "common.wire.codec:decode_preview",
    "decode_stats": "common.wire.codec:decode_stats",
    "decode_summary": "common.wire.codec:decode_summary",
    "decode_summary_model": "common.wire.codec:decode_summary_model",
    "decode_weights": "common.wire.codec:decode_weights",
    "decoder": "common.wire.codec:decoder",
    "encode_episode": "common.wire.codec:encode_episode",
    "encode_experience": "common.wire.codec:encode_experience",
    "encode_heartbeat": "common.wire.codec:encode_heartbeat",
    "encode_pace": "common.wire.codec:encode_pace",
    "encode_preview": "common.wire.codec:encode_preview",
    "encode_stats": "common.wire.codec:encode_stats",
    "encode_summary": "common.wire.codec:encode_summary",
    "encode_weights": "common.wire.codec:encode_weights",
    "episode_from_dict": "common.wire.codec:episode_from_dict",
    "experience_limit": "common.wire.codec:experience_limit",
    "summary_json": "common.wire.codec:summary_json",
    "summary_model": "common.wire.codec:summary_model",
    "tensor_spec": "common.wire.codec:tensor_spec",
    "weights_digest": "common.wire.codec:weights_digest",
    "wire_type": "common.wire.schema:wire_type",
}

__getattr__ = moved.attribute_finder(__name__, MOVED)
