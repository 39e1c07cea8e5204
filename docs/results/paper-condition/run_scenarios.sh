#!/bin/bash
# Stage 5 of PLAN.md: each stored scenario setting that was chosen on a seed it is reported on, rerun on
# training seeds it was not chosen on (7000-7002) and evaluated on seeds outside 12345-12349
# (32000-32004), for the 30 minutes of its headline run; the stored settings, nothing on the command
# line. Resumable like run.sh. The figures go to docs/results/scenarios/<scenario>/fresh-seeds/.
set -euo pipefail
cd "$(dirname "$0")/../../.."
NCPDOOM=${NCPDOOM:-.venv/bin/ncpdoom}
for scenario in defend_the_center my_way_home health_gathering; do
  $NCPDOOM compare --scenario $scenario --models ncp --first-seed 7000 --seeds 3 --max-minutes 30 \
    --eval-seed 32000 --actors 2 --set monitor.http_port=0 \
    --out docs/results/scenarios/$scenario/fresh-seeds
done
