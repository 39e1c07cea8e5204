"""Training (torch): the DRQN update (:mod:`~common.learning.drqn`), sequence replay, the learner core
that admits experience and paces updates (:mod:`~common.learning.learner`, :mod:`~common.learning.pacing`),
checkpoints, the device and the in-process serial loop.

This file imports no module of the package (only :mod:`common.moved`): a thin actor imports
:mod:`common.learning.pacing` without torch. The names in :data:`MOVED`, imported from
``common.learning`` itself, resolve with a warning that names their home (and import torch then).
"""

from common import moved

MOVED = {
    "Batch": "common.learning.replay:Batch",
    "DRQNLearner": "common.learning.drqn:DRQNLearner",
    "METRIC_KEYS": "common.learning.drqn:METRIC_KEYS",
    "Net": "common.learning.drqn:Net",
    "compute_targets": "common.learning.drqn:compute_targets",
    "drqn_loss": "common.learning.drqn:drqn_loss",
    "online_and_target_q": "common.learning.drqn:online_and_target_q",
    "policy_state": "common.learning.drqn:policy_state",
    "seq_priority": "common.learning.replay:seq_priority",
    "train_mask": "common.learning.drqn:train_mask",
}

__getattr__ = moved.attribute_finder(__name__, MOVED)
