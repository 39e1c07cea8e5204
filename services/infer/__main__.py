import sys

from services.bus import service_main
from services.infer.service import add_arguments, run

sys.exit(service_main("infer", add_arguments, run))
