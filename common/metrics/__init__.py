"""What a run reports: the rolling summary and the episode CSV (:mod:`~common.metrics.run_metrics`) and the
TensorBoard scalars (:mod:`~common.metrics.tensorboard`). Torch-free: the monitor imports it.

The names in :data:`MOVED`, imported from ``common.metrics`` itself, resolve with a warning that names
their home.
"""

from common import moved

MOVED = {
    "ActorFigures": "common.wire.schema:ActorFigures",
    "CSV_COLUMNS": "common.metrics.run_metrics:CSV_COLUMNS",
    "EpisodeCsv": "common.metrics.run_metrics:EpisodeCsv",
    "EpisodeRecord": "common.wire.schema:EpisodeRecord",
    "EpisodeWindow": "common.metrics.run_metrics:EpisodeWindow",
    "Heartbeat": "common.wire.schema:Heartbeat",
    "LearnerFigures": "common.wire.schema:LearnerFigures",
    "LearnerStats": "common.wire.schema:LearnerStats",
    "MAX_PROCESSES": "common.metrics.run_metrics:MAX_PROCESSES",
    "MODES": "common.metrics.run_metrics:MODES",
    "ModeFigures": "common.wire.schema:ModeFigures",
    "MonitorFigures": "common.wire.schema:MonitorFigures",
    "ProcessState": "common.metrics.run_metrics:ProcessState",
    "ROLE_ACTOR": "common.wire.keys:ROLE_ACTOR",
    "ROLE_LEARNER": "common.wire.keys:ROLE_LEARNER",
    "ROLE_MONITOR": "common.wire.keys:ROLE_MONITOR",
    "RateMeter": "common.metrics.run_metrics:RateMeter",
    "RunMetrics": "common.metrics.run_metrics:RunMetrics",
    "Summary": "common.wire.schema:Summary",
    "build_summary": "common.metrics.run_metrics:build_summary",
    "format_line": "common.metrics.run_metrics:format_line",
    "read_episodes_csv": "common.metrics.run_metrics:read_episodes_csv",
    "score_decimals": "common.metrics.run_metrics:score_decimals",
    "write_summary": "common.metrics.run_metrics:write_summary",
}

__getattr__ = moved.attribute_finder(__name__, MOVED)
