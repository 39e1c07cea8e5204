"""``python -m services.infer``: the infer on its own (the same flags as ``ncpdoom infer``)."""

import sys

from services.cli import service_main
from services.infer.service import add_arguments, run

sys.exit(service_main("infer", add_arguments, run))
