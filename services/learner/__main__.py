"""``python -m services.learner``: the learner on its own (the same flags as ``ncpdoom learner``)."""

import sys

from services.cli import service_main
from services.learner.service import add_arguments, run

sys.exit(service_main("learner", add_arguments, run))
