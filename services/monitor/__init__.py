"""The monitor service: episodes, learner stats and presence in; the run summary out."""

from services.monitor.service import add_arguments, run

__all__ = ["add_arguments", "run"]
