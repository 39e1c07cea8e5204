#!/bin/bash
# Stage 5 of PLAN.md: each stored scenario setting that was chosen on a seed it is reported on, rerun on
# training seeds it was not chosen on (7000-7002) and evaluated on seeds outside 12345-12349
# (32000-32004), for the 30 minutes of its headline run; the stored settings, nothing on the command
# line. Resumable like run.sh. The figures go to docs/results/scenarios/<scenario>/fresh-seeds/, and
# their table beside the selection runs to docs/results/scenarios/README.md (fresh_seeds.py).
set -euo pipefail
cd "$(dirname "$0")/../../.."
NCPDOOM=${NCPDOOM:-.venv/bin/ncpdoom}
PY=${PY:-.venv/bin/python}
run=(--models ncp --max-minutes 30 --eval-seed 32000 --actors 2 --set monitor.http_port=0)
for scenario in defend_the_center my_way_home health_gathering; do
  out=docs/results/scenarios/$scenario/fresh-seeds
  for seed in 7000 7001 7002; do  # one seed at a time, evaluated before the next starts
    $NCPDOOM compare --scenario $scenario --first-seed $seed --seeds 1 "${run[@]}" --out $out
  done
  $NCPDOOM compare --scenario $scenario --first-seed 7000 --seeds 3 "${run[@]}" --out $out --no-train
done
$PY docs/results/scenarios/fresh_seeds.py
