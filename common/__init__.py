"""ncpdoom's pure library: configuration, the game, the wire, the agent, learning and metrics.

Nothing in here opens a network connection; the processes in ``services/`` wrap it.
"""

import os

# The frame resize is two small matrix products: a multi-threaded BLAS spins its idle threads and
# takes a whole core from the learner beside it. Set before numpy loads (a caller's setting wins).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from common import moved  # noqa: E402  (after the thread settings above)

moved.install()
