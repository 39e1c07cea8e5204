import sys

from services.actor.service import add_arguments, run
from services.bus import service_main

sys.exit(service_main("actor", add_arguments, run))
