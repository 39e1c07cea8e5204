import sys

from services.bus import service_main
from services.learner.service import add_arguments, run

sys.exit(service_main("learner", add_arguments, run))
