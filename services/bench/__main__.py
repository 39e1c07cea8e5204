"""``python -m services.bench NAME``: the same as ``ncpdoom bench NAME``."""

import sys

from services.bench import add_arguments, run
from services.cli import service_main

if __name__ == "__main__":
    sys.exit(service_main("bench", add_arguments, run))
