"""What a run reports: the rolling summary and the episode CSV (:mod:`~common.metrics.summary`) and the
TensorBoard scalars (:mod:`~common.metrics.tensorboard`). Torch-free: the monitor imports it.

Names once imported from ``common.metrics`` itself still resolve, with a warning that names their home.
"""

from common import moved

MOVED = {
    "ActorFigures": "common.wire.schema:ActorFigures",
    "CSV_COLUMNS": "common.metrics.summary:CSV_COLUMNS",
    "EpisodeCsv": "common.metrics.summary:EpisodeCsv",
    "EpisodeRecord": "common.wire.schema:EpisodeRecord",
    "EpisodeWindow": "common.metrics.summary:EpisodeWindow",
    "Heartbeat": "common.wire.schema:Heartbeat",
    "LearnerFigures": "common.wire.schema:LearnerFigures",
    "LearnerStats": "common.wire.schema:LearnerStats",
    "MAX_PROCESSES": "common.metrics.summary:MAX_PROCESSES",
    "MODES": "common.metrics.summary:MODES",
    "ModeFigures": "common.wire.schema:ModeFigures",
    "MonitorFigures": "common.wire.schema:MonitorFigures",
    "ProcessState": "common.metrics.summary:ProcessState",
    "ROLE_ACTOR": "common.wire.keys:ROLE_ACTOR",
    "ROLE_LEARNER": "common.wire.keys:ROLE_LEARNER",
    "ROLE_MONITOR": "common.wire.keys:ROLE_MONITOR",
    "RateMeter": "common.metrics.summary:RateMeter",
    "RunMetrics": "common.metrics.summary:RunMetrics",
    "Summary": "common.wire.schema:Summary",
    "build_summary": "common.metrics.summary:build_summary",
    "format_line": "common.metrics.summary:format_line",
    "read_episodes_csv": "common.metrics.summary:read_episodes_csv",
    "score_decimals": "common.metrics.summary:score_decimals",
    "write_summary": "common.metrics.summary:write_summary",
}

__getattr__ = moved.attribute_finder(__name__, MOVED)
