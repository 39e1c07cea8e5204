"""``python -m services.monitor``: the monitor on its own (the same flags as ``ncpdoom monitor``)."""

import sys

from services.cli import service_main
from services.monitor.service import add_arguments, run

sys.exit(service_main("monitor", add_arguments, run))
