#!/bin/bash
# bench actor with the environments stepped in turn (actor.parallel_envs=false) and on threads (the
# default), at 2 and at 8 envs (the default), one run after the other: docs/performance.md, issue 17.
#   bash docs/perf/actor-threads.sh [OUT_DIR]
set -euo pipefail
out=${1:-docs/perf}
ncpdoom=${NCPDOOM:-.venv/bin/ncpdoom}
for envs in 2 8; do
  for parallel in false true; do
    echo "== envs $envs parallel_envs $parallel $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    "$ncpdoom" bench actor --set actor.envs=$envs --set actor.parallel_envs=$parallel \
      --json "$out/threads-actor-envs$envs-parallel-$parallel.json" | tail -1
  done
done
