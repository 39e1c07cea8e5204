#!/bin/bash
# NCP against GRU on ViZDoom's standard scenarios: per scenario, 3 seeds of each head through
# `ncpdoom up --actors 2` for 30 minutes with the scenario's settings (common/scenarios.py), then the
# paper's protocol (5 x 30 greedy episodes) clean and at sigma 50 on the paper's state, and compare's
# report with the curves and Welch's t-tests. About 3 hours per scenario on a 2-core machine (6 runs x
# 30 min); resumable: rerunning skips what is done.
#   bash docs/results/scenarios/run.sh [SCENARIO ...]      (default: the six scenarios with a stored setting)
set -eu
cd "$(dirname "$0")/../../.."
NCPDOOM=${NCPDOOM:-.venv/bin/ncpdoom}
scenarios=("$@")
[ ${#scenarios[@]} -gt 0 ] || scenarios=(defend_the_center health_gathering take_cover defend_the_line
                                         my_way_home deadly_corridor)
for scenario in "${scenarios[@]}"; do
  $NCPDOOM compare --scenario "$scenario" --models ncp,gru --seeds 3 --max-minutes 30 \
    --out "docs/results/scenarios/$scenario/compare" --set monitor.http_port=0
done
