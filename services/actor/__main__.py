"""``python -m services.actor``: the actor on its own (the same flags as ``ncpdoom actor``)."""

import sys

from services.actor.service import add_arguments, run
from services.cli import service_main

sys.exit(service_main("actor", add_arguments, run))
