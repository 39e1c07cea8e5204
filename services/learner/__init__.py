"""The learner process: experience in, DRQN updates, weights and stats out, checkpoints on disk."""
